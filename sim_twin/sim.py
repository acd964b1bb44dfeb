"""`TwinSim`: the MuJoCo model and data, the arm's controller and the hand, behind one lock.

Every method takes the lock, so the physics thread, the node's arm thread, the renderer and the
reset queryable may call it from their own threads. Joint positions cross this boundary in the
real arm's convention (`scene.JOINT_OFFSETS_RAD` applied); poses are the TCP in the base frame,
xyz m + quaternion xyzw.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from . import control
from .fairlock import FairRLock
from .gripper import MAX_WIDTH_M, GripperModel, GripperReading
from .objects import COLOURS, POOL
from .scene import (ARM_JOINTS, CAMERA_NAME, FINGER_JOINTS, HEADLIGHT_AMBIENT, HEADLIGHT_DIFFUSE,
                    JOINT_OFFSETS_RAD, LIGHT_NAME, SUN_DIFFUSE, TORQUE_LIMITS_NM, camera_quat)
from .layout import Episode, Task

# franka-node's ready pose, wire convention.
READY_Q_RAD = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
OBJECTS = tuple(POOL)
# An object counts as held when the TCP is this close to its centre and the hand is not open.
HELD_DISTANCE_M = 0.04


@dataclass(frozen=True)
class ArmReading:
    """One consistent copy of the arm, as franka-node's `RobotState` carries it."""
    time_s: float
    q_rad: np.ndarray
    dq_radps: np.ndarray
    tau_ext_nm: np.ndarray
    o_t_ee: np.ndarray  # 4x4
    pose: np.ndarray  # xyz + quaternion xyzw
    f_ext: np.ndarray  # 6, base frame
    target: np.ndarray  # the session's current target (pose or q), or the pose outside one
    joints_session: bool
    gripper: GripperReading


class TwinSim:
    def __init__(self, model: mujoco.MjModel, task: Task, seed: int,
                 gains: control.ImpedanceGains = control.ImpedanceGains(),
                 budget: control.Budget = control.Budget()):
        self.model, self.data = model, mujoco.MjData(model)
        self.lock = FairRLock()  # the arm thread's 100 Hz readings never wait behind physics
        self.gains, self.budget = gains, budget
        self.dt_s = float(model.opt.timestep)
        self._site = model.site("tcp").id
        self._dofs = np.array([model.joint(j).dofadr[0] for j in ARM_JOINTS])
        self._qadr = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._fingers_q = np.array([model.joint(j).qposadr[0] for j in FINGER_JOINTS])
        self._fingers_v = np.array([model.joint(j).dofadr[0] for j in FINGER_JOINTS])
        self._reader = control.KinematicsReader(model, self.data, self._site, self._qadr,
                                                 self._dofs)
        self._motors = np.array([model.actuator(f"m{i}").id for i in range(1, 8)])
        self._finger_act = np.array([model.actuator(f"finger{i}").id for i in (1, 2)])
        # The 1 kHz path's views, bound once (each MjData/MjModel attribute access builds one).
        self._ctrl, self._forcerange = self.data.ctrl, model.actuator_forcerange
        self._qpos, self._qvel = self.data.qpos, self.data.qvel
        self._objects = {n: (model.joint(n).qposadr[0], model.joint(n).dofadr[0]) for n in OBJECTS}
        self.gripper = GripperModel()
        self._visuals = _Visuals(model)
        self.task, self.seed, self.episode_id = task, seed, ""
        self.reset(task, seed)

    # -- episodes --------------------------------------------------------------------------

    def reset(self, task: Task, seed: int, episode_id: str = "") -> None:
        """Lays out `task` for `seed` (poses, recolours, light and camera jitter), puts the arm at
        the ready pose with the hand open, and re-seeds a running session at the new pose (as if
        the arm had been moved there)."""
        episode = task.episode(seed)
        with self.lock:
            self.task, self.seed, self.episode_id, self.episode = task, seed, episode_id, episode
            d = self.data
            d.qvel[:], d.qacc_warmstart[:] = 0.0, 0.0
            d.qpos[self._qadr] = READY_Q_RAD - JOINT_OFFSETS_RAD
            d.qpos[self._fingers_q] = MAX_WIDTH_M / 2
            self._visuals.apply(episode)
            for name, pose in episode.poses.items():
                adr = self._objects[name][0]
                d.qpos[adr:adr + 3] = pose[:3]
                d.qpos[adr + 3:adr + 7] = np.r_[pose[6], pose[3:6]]  # MuJoCo is wxyz
            mujoco.mj_forward(self.model, d)
            self.gripper.reset(MAX_WIDTH_M)
            mode, fraction = getattr(self, "mode", "hold"), getattr(self, "_joint_otg", None)
            self._hold()
            if mode == "cartesian":
                self.start_cartesian()
            elif mode == "joints":
                self.start_joints(fraction.fraction)

    # -- sessions (called by the node) -----------------------------------------------------

    def _kin(self) -> control.ArmKinematics:
        return self._reader.read()

    def _hold(self) -> None:
        """No session: the arm holds where it is (the robot's brakes and idle controller)."""
        self.mode = "hold"
        self._joint_otg = control.JointOtg(self.data.qpos[self._qadr], 1.0)
        self._otg = None

    def start_cartesian(self) -> np.ndarray:
        """Starts the Cartesian loop; its start target, the measured pose."""
        with self.lock:
            k = self._kin()
            pose = np.r_[k.position, k.quaternion]
            self._otg, self._q_null, self.mode = control.CartesianOtg(pose, self.budget), k.q, "cartesian"
            return pose

    def start_joints(self, fraction: float) -> np.ndarray:
        """Starts a joints loop at `fraction` of the limits; its start target, q (wire)."""
        with self.lock:
            q = self.data.qpos[self._qadr].copy()
            self._joint_otg, self.mode = control.JointOtg(q, fraction), "joints"
            return q + JOINT_OFFSETS_RAD

    def set_target(self, data7) -> None:
        with self.lock:
            if self.mode == "cartesian":
                self._otg.target = np.array(data7, dtype=float)
            elif self.mode == "joints":
                self._joint_otg.target = np.asarray(data7, dtype=float) - JOINT_OFFSETS_RAD

    def brake(self) -> None:
        """The loop's stop begins: the goal becomes where the desired motion can stop."""
        with self.lock:
            if self.mode == "cartesian":
                self._otg.brake()
            elif self.mode == "joints":
                self._joint_otg.brake()

    def settled(self) -> bool:
        """The desired motion has stopped and the arm is (almost) at rest."""
        with self.lock:
            otg = self._otg if self.mode == "cartesian" else self._joint_otg
            return otg.at_rest and float(np.max(np.abs(self.data.qvel[self._dofs]))) < 0.02

    def end_session(self) -> None:
        """The loop has stopped: the arm holds where it is."""
        with self.lock:
            self._hold()

    def speed(self) -> float:
        with self.lock:
            return float(np.max(np.abs(self.data.qvel[self._dofs])))

    # -- the hand --------------------------------------------------------------------------

    def gripper_width(self, width_m: float) -> None:
        with self.lock:
            self.gripper.command_width(width_m)

    def gripper_grasp(self, width_m: float, force_n: float) -> None:
        with self.lock:
            self.gripper.grasp(width_m, force_n)

    def gripper_stop(self) -> None:
        with self.lock:
            self.gripper.stop()

    # -- physics ---------------------------------------------------------------------------

    def step(self, n: int = 1) -> None:
        with self.lock:
            for _ in range(n):
                mujoco.mj_step1(self.model, self.data)
                self._control()
                mujoco.mj_step2(self.model, self.data)

    def _control(self) -> None:
        k = self._kin()
        if self.mode == "cartesian":
            self._otg.step(self.dt_s, k.position, k.quaternion)
            tau = control.cartesian_torque(k, self._otg, self._q_null, self.gains)
        else:
            self._joint_otg.step(self.dt_s)
            tau = control.joint_torque(k, self._joint_otg.q, self.gains)
        self._ctrl[self._motors] = np.minimum(np.maximum(tau, -TORQUE_LIMITS_NM), TORQUE_LIMITS_NM)
        q1, q2 = self._qpos[self._fingers_q].tolist()
        v1, v2 = self._qvel[self._fingers_v].tolist()
        setpoint, force = self.gripper.step(self.dt_s, q1 + q2, v1 + v2)
        self._ctrl[self._finger_act] = setpoint
        self._forcerange[self._finger_act] = (-force, force)

    # -- readings --------------------------------------------------------------------------

    def reading(self) -> ArmReading:
        with self.lock:
            d = self.data
            k = self._kin()
            tau_ext = d.qfrc_constraint[self._dofs].copy()
            o_t_ee = np.eye(4)
            o_t_ee[:3, :3], o_t_ee[:3, 3] = k.rotation, k.position
            pose = np.r_[k.position, k.quaternion]
            if self.mode == "cartesian":
                target = self._otg.target.copy()
            elif self.mode == "joints":
                target = self._joint_otg.target + JOINT_OFFSETS_RAD
            else:
                target = pose
            return ArmReading(
                time_s=float(d.time), q_rad=k.q + JOINT_OFFSETS_RAD, dq_radps=k.dq,
                tau_ext_nm=tau_ext, o_t_ee=o_t_ee, pose=pose,
                f_ext=np.linalg.pinv(k.jacobian.T) @ tau_ext, target=target,
                joints_session=self.mode == "joints", gripper=self.gripper.state())

    def object_poses(self) -> dict[str, np.ndarray]:
        """name -> [x, y, z, qx, qy, qz, qw]."""
        with self.lock:
            out = {}
            for name, (adr, _) in self._objects.items():
                p = self.data.qpos[adr:adr + 7]
                out[name] = np.r_[p[:3], p[4:7], p[3]]
            return out

    def object_speed(self, name: str) -> float:
        with self.lock:
            dof = self._objects[name][1]
            return float(np.linalg.norm(self.data.qvel[dof:dof + 3]))

    def held(self, name: str) -> bool:
        """`name` is between the fingers of a hand that is not open."""
        with self.lock:
            adr = self._objects[name][0]
            near = np.linalg.norm(self.data.qpos[adr:adr + 3] - self.data.site_xpos[self._site])
            width = float(np.sum(self.data.qpos[self._fingers_q]))
            return bool(near < HELD_DISTANCE_M and 0.005 < width < MAX_WIDTH_M - 0.004)

    def success(self) -> bool:
        with self.lock:
            return self.episode.success(self.object_poses(), self.object_speed, self.held)

    def copy_into(self, other: mujoco.MjData) -> float:
        """Copies the state for rendering into `other` (then `mj_forward` it unlocked)."""
        with self.lock:
            other.qpos[:], other.qvel[:], other.time = self.data.qpos, self.data.qvel, self.data.time
            return float(self.data.time)


class _Visuals:
    """An episode's camera, light, colours and parked bodies, set on the model from the scene's
    nominal values (never from the model's current ones: several sims may share one model).
    Parked bodies (not on the table) float still with their contacts off: no physics cost."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.camera, self.light = model.camera(CAMERA_NAME).id, model.light(LIGHT_NAME).id
        self.geoms = {n: np.flatnonzero(model.geom_bodyid == model.body(n).id) for n in OBJECTS}

    def apply(self, episode: Episode) -> None:
        m, k = self.model, episode.light_scale
        m.cam_pos[self.camera] = episode.camera_pos_m
        m.cam_quat[self.camera] = camera_quat(episode.camera_pos_m, episode.camera_look_at_m)
        m.light_diffuse[self.light] = min(1.0, SUN_DIFFUSE * k)
        m.vis.headlight.ambient = min(1.0, HEADLIGHT_AMBIENT * k)
        m.vis.headlight.diffuse = min(1.0, HEADLIGHT_DIFFUSE * k)
        for body, geoms in self.geoms.items():
            m.geom_rgba[geoms] = episode.rgba.get(body, COLOURS[POOL[body].colour])
            parked = body not in episode.on_table
            m.body_gravcomp[m.body(body).id] = 1.0 if parked else 0.0
            m.geom_contype[geoms] = m.geom_conaffinity[geoms] = 0 if parked else 1
