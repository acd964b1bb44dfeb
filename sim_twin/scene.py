"""The tabletop scene as one MJCF string: the Panda of `gymnasium-robotics`, a table, cubes, a
bowl and the front camera. `build_model(physics_hz)` compiles it.

Conventions (the twin's cell):
- the world frame is the robot's base frame: link0 sits at the origin, z up, x forward;
- the table top is the plane z = 0, so the TCP workspace box of `safety/limits.py`
  (x 0.25..0.80, y -0.40..0.40, z 0.005..0.60) lies above the table in front of the arm;
- the TCP (`O_T_EE`) is the site `tcp` between the finger pads, z along the fingers (pointing
  down at the ready pose), x forward: a real cell sets the same frame with `set_EE`. This model's
  fingers are longer than the Franka Hand's, hence the grasp point rather than the flange + 0.1034 m.
"""

from __future__ import annotations

import re

import mujoco
import numpy as np

from .assets import franka_assets_dir, read_include

ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
# The model's joints 6 and 7 have other zeros than the real arm's; q on the wire is the real
# arm's: q_wire = q_model + JOINT_OFFSETS_RAD (checked: the ready pose's flange + 0.1034 m is the
# real (0.307, 0, 0.487) with the TCP rotation diag(1, -1, -1)).
JOINT_OFFSETS_RAD = np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.pi / 2, np.pi / 4])
TORQUE_LIMITS_NM = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
# Along link7's z, m: the middle of the finger pads.
TCP_OFFSET_M = 0.245
CUBE_HALF_M = 0.02
BOWL_RADIUS_M = 0.075
BOWL_WALL_HEIGHT_M = 0.04
CAMERA_NAME = "front"
CAMERA_FOVY_DEG = 65.0
CAMERA_POS_M = (1.20, 0.0, 0.75)
CAMERA_LOOK_AT_M = (0.45, 0.0, 0.22)
CUBES = {"red_cube": "0.85 0.10 0.10 1", "green_cube": "0.15 0.70 0.20 1",
         "blue_cube": "0.15 0.30 0.85 1"}


def _camera_xyaxes(pos, look_at) -> str:
    forward = np.subtract(look_at, pos)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.5f}" for v in (*right, *up))


def _cube(name: str, rgba: str) -> str:
    h = CUBE_HALF_M
    return (f'<body name="{name}" pos="0.5 0 {h}"><freejoint name="{name}"/>'
            f'<geom type="box" size="{h} {h} {h}" rgba="{rgba}" mass="0.05" friction="1.5 0.02 0.001"'
            f' condim="4" solref="0.004 1"/></body>')


def _bowl() -> str:
    walls, n = [], 12
    r, t, hh = BOWL_RADIUS_M, 0.005, BOWL_WALL_HEIGHT_M / 2
    half_len = r * np.tan(np.pi / n) + t
    for i in range(n):
        a = 2 * np.pi * i / n
        walls.append(f'<geom type="box" size="{t} {half_len:.4f} {hh}" pos="{r * np.cos(a):.4f} '
                     f'{r * np.sin(a):.4f} {hh + 0.005}" euler="0 0 {a:.4f}" class="bowl"/>')
    return (f'<body name="bowl" pos="0.5 0.2 0"><freejoint name="bowl"/>'
            f'<geom type="cylinder" size="{r + t} 0.0025" pos="0 0 0.0025" class="bowl" mass="0.2"/>'
            + "".join(walls) + "</body>")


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
    cubes = "".join(_cube(n, c) for n, c in CUBES.items())
    xyaxes = _camera_xyaxes(CAMERA_POS_M, CAMERA_LOOK_AT_M)
    return f"""<mujoco model="ecot_twin">
  {assets}
  <option timestep="{1.0 / physics_hz:.6f}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual><quality shadowsize="0"/><global offwidth="{max(width, 640)}" offheight="{max(height, 480)}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/></visual>
  <default><default class="bowl"><geom rgba="0.90 0.85 0.70 1" mass="0.02" friction="1 0.02 0.001"/>
  </default></default>
  <asset>
    <texture name="wood" type="2d" builtin="flat" rgb1="0.55 0.42 0.30" width="8" height="8"/>
    <material name="table" texture="wood" reflectance="0"/>
    <material name="floor" rgba="0.30 0.30 0.33 1" reflectance="0"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" castshadow="false" pos="0.5 0 2" dir="0 0 -1"
           diffuse="0.6 0.6 0.6" specular="0 0 0"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" material="floor"/>
    <geom name="table" type="box" pos="0.45 0 -0.025" size="0.60 0.70 0.025" material="table"
          friction="1 0.02 0.001"/>
    {chain}
    {cubes}
    {_bowl()}
    <camera name="{CAMERA_NAME}" pos="{' '.join(map(str, CAMERA_POS_M))}" xyaxes="{xyaxes}"
            fovy="{CAMERA_FOVY_DEG}"/>
  </worldbody>
  <actuator>{motors}{fingers}</actuator>
</mujoco>"""


def build_model(physics_hz: int, width: int = 640, height: int = 480) -> mujoco.MjModel:
    """The compiled scene, with the TCP site added and the joints' passive damping made the real
    arm's (small): the Kitchen model's 100 Nms/rad would eat the controller's torque."""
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
    return model
