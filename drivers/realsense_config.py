"""`RealSenseConfig`: the D455 capture settings, frozen and checked, with errors that say what to
do. Built by the camera worker from the run config's `camera:` section."""

from __future__ import annotations

from dataclasses import dataclass

# Stream modes a D455 offers for BOTH color and depth (firmware 5.x, USB 3): width, height, fps.
D455_RESOLUTIONS = ((1280, 720), (848, 480), (640, 480), (640, 360), (424, 240))
D455_FPS = (5, 15, 30, 60)


@dataclass(frozen=True)
class RealSenseConfig:
    # Color and depth resolution and rate; depth is aligned to color, so both share them.
    width: int = 640
    height: int = 480
    fps: int = 30
    # Also stream depth (z16, aligned to color). False: color only.
    depth: bool = True
    # Open this serial number; "" opens the only camera present (an error if there are several).
    serial: str = ""
    # Frames are dropped for this long after each (re)connect so auto-exposure settles.
    warmup_s: float = 1.0
    # No frameset for this long means the device is lost (USB drop): reconnect.
    frame_timeout_s: float = 1.0
    # Reconnect backoff: first delay, doubled after each failed attempt, up to the max.
    reconnect_backoff_s: float = 0.5
    reconnect_backoff_max_s: float = 8.0
    # Color auto-exposure on (the warm-up lets it settle); False keeps the sensor's setting.
    auto_exposure: bool = True
    # Depth units to set on the device, m per z16 unit (the D455's default is 0.001); 0 keeps it.
    depth_units_m: float = 0.0
    # Device hardware clock for timestamps (global time off); False: host-synced global time.
    hardware_timestamps: bool = True
    # Reject modes the D455 does not list (a software device or a recording may use others).
    check_d455_modes: bool = True

    def __post_init__(self):
        if self.check_d455_modes:
            if (self.width, self.height) not in D455_RESOLUTIONS:
                modes = ", ".join(f"{w}x{h}" for w, h in D455_RESOLUTIONS)
                raise ValueError(f"camera {self.width}x{self.height}: the D455 streams color and "
                                 f"depth at {modes}; 640x480 is the usual choice")
            if self.fps not in D455_FPS:
                raise ValueError(f"camera fps {self.fps}: the D455 streams color and depth at "
                                 f"{', '.join(map(str, D455_FPS))} fps; use 30")
        if not 1 <= self.fps <= 90:
            raise ValueError(f"camera fps {self.fps}: must be within 1..90")
        if self.warmup_s < 0 or self.frame_timeout_s <= 0:
            raise ValueError("warmup_s must be >= 0 and frame_timeout_s > 0")
        if not 0 < self.reconnect_backoff_s <= self.reconnect_backoff_max_s:
            raise ValueError("reconnect backoff: need 0 < reconnect_backoff_s <= "
                             "reconnect_backoff_max_s")
        if not (self.depth_units_m == 0 or 1e-6 <= self.depth_units_m <= 0.01):
            raise ValueError(f"depth_units_m {self.depth_units_m}: 0 (keep) or 1e-6..0.01 m")

    @property
    def frame_period_s(self) -> float:
        return 1.0 / self.fps
