"""The twin's object pool: every movable body the scene compiles, with its shape, colour and how
the hand grasps it. An explicit registry (`POOL`, body name -> `ObjectSpec`); the tasks choose
which bodies stand on the table in an episode, and the rest are parked under the table, where the
camera cannot see them and the arm cannot reach them.

Sizes are half-extents, m, MuJoCo's convention. `grasp_period_rad` is the yaw symmetry of the
shape seen from above (a cube: a quarter turn; a bar: a half turn; a cylinder: 0 = any yaw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# Named colours, RGBA. The OOD set recolours bodies with the ones no training task uses.
COLOURS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.10, 0.10, 1.0), "green": (0.15, 0.70, 0.20, 1.0),
    "blue": (0.15, 0.30, 0.85, 1.0), "yellow": (0.92, 0.82, 0.12, 1.0),
    "orange": (0.95, 0.50, 0.08, 1.0), "white": (0.92, 0.92, 0.90, 1.0),
    "purple": (0.55, 0.20, 0.70, 1.0), "cyan": (0.10, 0.75, 0.80, 1.0),
    "cream": (0.90, 0.85, 0.70, 1.0), "grey": (0.70, 0.72, 0.75, 1.0),
}
UNSEEN_COLOURS = ("purple", "cyan")


@dataclass(frozen=True)
class ObjectSpec:
    kind: str  # the noun in instructions and labels: "cube", "bar", "can", ...
    colour: str
    geom: str  # "box" | "cylinder" | "bowl" | "plate"
    size_m: tuple[float, ...]  # box: (hx, hy, hz); cylinder: (radius, half height)
    mass_kg: float = 0.05
    grasp_period_rad: float = math.pi / 2
    movable: bool = True  # the expert may pick it up

    @property
    def half_height_m(self) -> float:
        return {"box": lambda s: s[2], "cylinder": lambda s: s[1], "bowl": lambda s: 0.0025,
                "plate": lambda s: s[1]}[self.geom](self.size_m)

    @property
    def half_extent_m(self) -> tuple[float, float, float]:
        """Half-extents of the body's bounding box in its own frame (for labels' boxes)."""
        if self.geom == "box":
            return self.size_m
        if self.geom == "bowl":
            return (BOWL_RADIUS_M + 0.005, BOWL_RADIUS_M + 0.005, BOWL_WALL_HEIGHT_M / 2 + 0.0025)
        r, hh = self.size_m
        return (r, r, hh)

    @property
    def footprint_m(self) -> float:
        """Radius of the body's footprint on the table (for non-overlapping layouts)."""
        hx, hy, _ = self.half_extent_m
        return math.hypot(hx, hy)

    def name(self, colour: str | None = None) -> str:
        """What instructions and labels call it: "red cube"; the bowl and plate by kind alone
        (unless recoloured)."""
        if colour is None and not self.movable:
            return self.kind
        return f"{colour or self.colour} {self.kind}"


CUBE_HALF_M = 0.02
BOWL_RADIUS_M = 0.075
BOWL_WALL_HEIGHT_M = 0.04
PLATE_RADIUS_M = 0.07
PLATE_HALF_HEIGHT_M = 0.005

_CUBE = (CUBE_HALF_M,) * 3
POOL: dict[str, ObjectSpec] = {
    "red_cube": ObjectSpec("cube", "red", "box", _CUBE),
    "green_cube": ObjectSpec("cube", "green", "box", _CUBE),
    "blue_cube": ObjectSpec("cube", "blue", "box", _CUBE),
    "yellow_cube": ObjectSpec("cube", "yellow", "box", _CUBE),
    "red_cube_2": ObjectSpec("cube", "red", "box", _CUBE),
    "green_bar": ObjectSpec("bar", "green", "box", (0.045, 0.015, 0.02), grasp_period_rad=math.pi),
    "blue_can": ObjectSpec("can", "blue", "cylinder", (0.02, 0.03), grasp_period_rad=0.0),
    "orange_block": ObjectSpec("block", "orange", "box", (0.02, 0.02, 0.03), mass_kg=0.06),
    "white_cube": ObjectSpec("small cube", "white", "box", (0.016,) * 3, mass_kg=0.04),
    "cyan_bottle": ObjectSpec("bottle", "cyan", "cylinder", (0.018, 0.045), mass_kg=0.06,
                              grasp_period_rad=0.0),
    "bowl": ObjectSpec("bowl", "cream", "bowl", (BOWL_RADIUS_M, BOWL_WALL_HEIGHT_M / 2),
                       mass_kg=0.2, movable=False),
    "plate": ObjectSpec("plate", "grey", "plate", (PLATE_RADIUS_M, PLATE_HALF_HEIGHT_M),
                        mass_kg=0.3, movable=False),
}

# Where unused bodies wait: on the floor under the table (z of the floor -0.75 m), spread in y.
PARK_X_M = 0.45
PARK_Z_M = -0.75


def park_pose(index: int) -> tuple[float, float, float]:
    """The parking spot of the `index`-th body of the pool (xyz, m)."""
    return (PARK_X_M + 0.2 * (index % 3) - 0.2, -0.5 + 0.2 * (index // 3), PARK_Z_M + 0.05)


def spec(body: str) -> ObjectSpec:
    if body not in POOL:
        raise KeyError(f"unknown twin object {body!r}; known: {', '.join(POOL)}")
    return POOL[body]
