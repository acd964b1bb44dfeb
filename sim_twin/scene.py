"""The tabletop scene as one MJCF string: the Panda of `gymnasium-robotics`, a table, every body
of the object pool (`objects.POOL`: cubes, a bar, a can, a block, a bowl, a plate, ...) and the
front camera. `build_model(physics_hz)` compiles it; tasks choose which bodies stand on the table.

Conventions (the twin's cell):
- the world frame is the robot's base frame: link0 sits at the origin, z up, x forward;
- the table top is the plane z = 0, so the TCP workspace box of `safety/limits.py`
  (x 0.25..0.80, y -0.40..0.40, z 0.005..0.60) lies above the table in front of the arm;
- the TCP (`O_T_EE`) is the site `tcp` between the finger pads, z along the fingers (pointing
  down at the ready pose), x forward: a real cell sets the same frame with `set_EE`. This model's
  fingers are longer than the Franka Hand's, hence the grasp point rather than the flange + 0.1034 m.
- rendering for a CPU rasteriser: no shadows, no reflections, no multisampling (`offsamples=0`:
  4x cheaper a frame, ~7 ms at 640x480; a real camera has no MSAA either) and the arm's collision
  hulls instead of its detailed meshes (`build_model(low_poly=True)`).
"""

from __future__ import annotations

import re

import mujoco
import numpy as np

from .assets import franka_assets_dir, read_include
from .objects import (BOWL_RADIUS_M, BOWL_WALL_HEIGHT_M, COLOURS, CUBE_HALF_M, POOL, ObjectSpec,
                      park_pose)

ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
# The model's joints 6 and 7 have other zeros than the real arm's; q on the wire is the real
# arm's: q_wire = q_model + JOINT_OFFSETS_RAD (checked: the ready pose's flange + 0.1034 m is the
# real (0.307, 0, 0.487) with the TCP rotation diag(1, -1, -1)).
JOINT_OFFSETS_RAD = np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.pi / 2, np.pi / 4])
TORQUE_LIMITS_NM = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
# Along link7's z, m: the middle of the finger pads.
TCP_OFFSET_M = 0.245
CAMERA_NAME = "front"
CAMERA_FOVY_DEG = 65.0
CAMERA_POS_M = (1.20, 0.0, 0.75)
CAMERA_LOOK_AT_M = (0.45, 0.0, 0.22)
# The legacy tasks' cubes (pick_place_cube, pick_place_green).
CUBES = ("red_cube", "green_cube", "blue_cube")
LIGHT_NAME = "sun"
# Nominal lighting (an episode scales it by its light jitter).
SUN_DIFFUSE = 0.6
HEADLIGHT_AMBIENT = 0.45
HEADLIGHT_DIFFUSE = 0.5
__all__ = ["BOWL_RADIUS_M", "BOWL_WALL_HEIGHT_M", "CUBE_HALF_M", "camera_quat", "build_model"]


def _camera_xyaxes(pos, look_at) -> str:
    forward = np.subtract(look_at, pos)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.5f}" for v in (*right, *up))


def camera_quat(pos, look_at) -> np.ndarray:
    """MuJoCo's camera quaternion (wxyz) looking from `pos` at `look_at`, image up toward +z."""
    forward = np.subtract(look_at, pos, dtype=float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.column_stack((right, up, -forward)).ravel())
    return quat


def _rgba(colour: str) -> str:
    return " ".join(f"{c:.3f}" for c in COLOURS[colour])


def _body(index: int, name: str, spec: ObjectSpec) -> str:
    x, y, z = park_pose(index)
    rgba = _rgba(spec.colour)
    if spec.geom == "bowl":
        inner = _bowl_geoms(rgba, spec.mass_kg)
    elif spec.geom == "plate":
        r, hh = spec.size_m
        inner = (f'<geom type="cylinder" size="{r} {hh}" pos="0 0 {hh}" rgba="{rgba}" '
                 f'mass="{spec.mass_kg}" friction="1 0.02 0.001"/>')
    else:
        size = " ".join(str(v) for v in spec.size_m)
        inner = (f'<geom type="{spec.geom}" size="{size}" rgba="{rgba}" mass="{spec.mass_kg}" '
                 f'friction="1.5 0.02 0.001" condim="4" solref="0.004 1"/>')
    # gravcomp="1" so that parked bodies can float (the episode sets it per body).
    return (f'<body name="{name}" pos="{x} {y} {z}" gravcomp="1"><freejoint name="{name}"/>'
            f'{inner}</body>')


def _bowl_geoms(rgba: str, mass_kg: float) -> str:
    walls, n = [], 12
    r, t, hh = BOWL_RADIUS_M, 0.005, BOWL_WALL_HEIGHT_M / 2
    half_len = r * np.tan(np.pi / n) + t
    for i in range(n):
        a = 2 * np.pi * i / n
        walls.append(f'<geom type="box" size="{t} {half_len:.4f} {hh}" pos="{r * np.cos(a):.4f} '
                     f'{r * np.sin(a):.4f} {hh + 0.005}" euler="0 0 {a:.4f}" class="bowl" '
                     f'rgba="{rgba}"/>')
    return (f'<geom type="cylinder" size="{r + t} 0.0025" pos="0 0 0.0025" class="bowl" '
            f'rgba="{rgba}" mass="{mass_kg}"/>' + "".join(walls))


def scene_xml(physics_hz: int, width: int = 640, height: int = 480) -> str:
    directory = franka_assets_dir()
    assets = read_include(directory / "assets.xml")
    assets = assets.replace('meshdir="franka_assets/meshes"', f'meshdir="{directory / "meshes"}"')
    assets = re.sub(r"<option[^>]*/>", "", assets)
    chain = read_include(directory / "chain.xml")
    motors = "".join(f'<motor name="m{i}" joint="{j}" ctrlrange="-{t} {t}" ctrllimited="true"/>'
                     for i, (j, t) in enumerate(zip(ARM_JOINTS, TORQUE_LIMITS_NM), 1))
    fingers = "".join(f'<position name="finger{i}" joint="{j}" kp="1000" kv="20" ctrlrange="0 0.04"'
                      f' forcelimited="true" forcerange="-35 35"/>'
                      for i, j in enumerate(FINGER_JOINTS, 1))
    bodies = "".join(_body(i, n, spec) for i, (n, spec) in enumerate(POOL.items()))
    xyaxes = _camera_xyaxes(CAMERA_POS_M, CAMERA_LOOK_AT_M)
    return f"""<mujoco model="ecot_twin">
  {assets}
  <option timestep="{1.0 / physics_hz:.6f}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="{max(width, 640)}" offheight="{max(height, 480)}"/>
    <headlight ambient="{HEADLIGHT_AMBIENT} {HEADLIGHT_AMBIENT} {HEADLIGHT_AMBIENT}"
               diffuse="{HEADLIGHT_DIFFUSE} {HEADLIGHT_DIFFUSE} {HEADLIGHT_DIFFUSE}" specular="0 0 0"/></visual>
  <default><default class="bowl"><geom mass="0.02" friction="1 0.02 0.001"/>
  </default></default>
  <asset>
    <texture name="wood" type="2d" builtin="flat" rgb1="0.55 0.42 0.30" width="8" height="8"/>
    <material name="table" texture="wood" reflectance="0"/>
    <material name="floor" rgba="0.30 0.30 0.33 1" reflectance="0"/>
  </asset>
  <worldbody>
    <light name="{LIGHT_NAME}" directional="true" castshadow="false" pos="0.5 0 2" dir="0 0 -1"
           diffuse="{SUN_DIFFUSE} {SUN_DIFFUSE} {SUN_DIFFUSE}" specular="0 0 0"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" material="floor"/>
    <geom name="table" type="box" pos="0.45 0 -0.025" size="0.60 0.70 0.025" material="table"
          friction="1 0.02 0.001"/>
    {chain}
    {bodies}
    <camera name="{CAMERA_NAME}" pos="{' '.join(map(str, CAMERA_POS_M))}" xyaxes="{xyaxes}"
            fovy="{CAMERA_FOVY_DEG}"/>
  </worldbody>
  <actuator>{motors}{fingers}</actuator>
</mujoco>"""


# Meshes with more faces than this are the Panda's detailed visuals (12k-21k faces each).
DETAILED_MESH_FACES = 1000
HIDDEN_GROUP, SHOWN_GROUP = 5, 2
ARM_RGBA = (0.92, 0.92, 0.92, 1.0)


def build_model(physics_hz: int, width: int = 640, height: int = 480,
                low_poly: bool = True) -> mujoco.MjModel:
    """The compiled scene, with the TCP site added and the joints' passive damping made the real
    arm's (small): the Kitchen model's 100 Nms/rad would eat the controller's torque.

    `low_poly`: the camera draws the arm's collision hulls (200-300 faces a link) instead of its
    136k-face visual meshes: 2.5x faster on a CPU rasteriser (19 vs 47 ms a 640x480 frame), the
    same silhouette. The served camera and the recorded demonstrations use the same setting."""
    spec = mujoco.MjSpec.from_string(scene_xml(physics_hz, width, height))
    link7 = spec.body("panda0_link7")
    c, s = np.cos(-np.pi / 8), np.sin(-np.pi / 8)
    link7.add_site(name="tcp", pos=[0, 0, TCP_OFFSET_M], quat=[c, 0, 0, s], size=[0.005] * 3,
                   rgba=[1, 0, 0, 0], group=4)
    model = spec.compile()
    for names, damping, armature in ((ARM_JOINTS, 0.5, 0.1), (FINGER_JOINTS, 2.0, 0.01)):
        dofs = [model.joint(n).dofadr[0] for n in names]
        model.dof_damping[dofs], model.dof_armature[dofs] = damping, armature
        model.dof_frictionloss[dofs] = 0.0
    if low_poly:
        _show_hulls(model)
    return model


def _show_hulls(model: mujoco.MjModel) -> None:
    meshes = np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_MESH)
    faces = model.mesh_facenum[model.geom_dataid[meshes]]
    detailed = meshes[(model.geom_group[meshes] == 0) & (faces > DETAILED_MESH_FACES)]
    hulls = meshes[model.geom_group[meshes] == 3]
    model.geom_group[detailed] = HIDDEN_GROUP
    model.geom_group[hulls] = SHOWN_GROUP
    model.geom_rgba[hulls] = ARM_RGBA
