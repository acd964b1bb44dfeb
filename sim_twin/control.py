"""The 1 kHz side of the twin, as the library's impedance backend does it: an online trajectory
generator (OTG) that walks a desired pose toward the latest accepted target under the node's
budget, a leash that keeps the desired pose near the measured one, and a torque law.

Why torques and not position actuators with IK: franka-node runs a Cartesian *impedance* loop,
so the twin's arm must be compliant the same way (a pushed arm gives, a blocked arm presses with
a bounded force, `tau_ext` means something) and track with the same lag. Pure numpy + mujoco.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

SQRT3 = math.sqrt(3.0)


# -- quaternions (x, y, z, w), scalar code: this runs at 1 kHz ---------------------------------

def quat_mul(a, b) -> np.ndarray:
    """a ⊗ b (apply b, then a)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array((aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz))


def quat_from_rotvec(r) -> np.ndarray:
    x, y, z = r
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return np.array((0.0, 0.0, 0.0, 1.0))
    s = math.sin(angle / 2) / angle
    return np.array((x * s, y * s, z * s, math.cos(angle / 2)))


def rotvec_between(q_from, q_to) -> np.ndarray:
    """The base-frame rotation vector taking `q_from` to `q_to`, angle in [0, pi]."""
    fx, fy, fz, fw = q_from
    x, y, z, w = quat_mul(q_to, (-fx, -fy, -fz, fw))
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return np.zeros(3)
    k = 2.0 * math.atan2(s, w) / s
    return np.array((x * k, y * k, z * k))


def _norm(v) -> float:
    return math.sqrt(float(v @ v))


@dataclass(frozen=True)
class ImpedanceGains:
    # franka-node's defaults: cartesian_stiffness 750 N/m, rotational = stiffness / 50.
    translational_n_per_m: float = 750.0
    rotational_nm_per_rad: float = 15.0
    nullspace_nm_per_rad: float = 2.0
    # The library's damping is 2*sqrt(k) (unit mass). The twin's joints lack the real arm's
    # friction, and at the TCP's effective mass (about 3 kg) 2*sqrt(k) leaves it underdamped
    # (ratio ~0.6: a stop bounced for 0.4 s). This scale brings the twin's settle near critical.
    damping_scale: float = 1.8
    # The library's joint impedance (libfranka's joint_impedance example gains).
    joint_nm_per_rad: tuple = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
    joint_damping_nms_per_rad: tuple = (50.0, 50.0, 50.0, 50.0, 30.0, 25.0, 15.0)


@dataclass(frozen=True)
class Budget:
    """franka-node's `budget` / `rotation_budget` (velocity, acceleration), and the leash. The
    translational budget is a norm applied per axis (0.3 m/s norm = 0.173 m/s per axis)."""
    velocity_mps: float = 0.3
    acceleration_mps2: float = 0.5
    angular_velocity_radps: float = 0.5
    angular_acceleration_radps2: float = 1.0
    leash_m: float = 0.025
    leash_rad: float = 0.15


# Franka Panda joint limits (FACTS.md), wire convention.
DQ_MAX_RADPS = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
DDQ_MAX_RADPS2 = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])


def _approach(distance, velocity, v_max, a_max, dt):
    """Velocity after one step of a time-optimal approach to `distance` away (elementwise)."""
    goal = np.sign(distance) * np.minimum(v_max, np.sqrt(2.0 * a_max * np.abs(distance)))
    return velocity + np.clip(goal - velocity, -a_max * dt, a_max * dt)


def _clip_norm(v, limit):
    n = _norm(v)
    return v if n <= limit else v * (limit / n)


class CartesianOtg:
    """The desired pose (xyz m, quaternion xyzw) walking toward `target` under the budget."""

    def __init__(self, pose, budget: Budget):
        self.budget = budget
        self.position = np.array(pose[:3], dtype=float)
        self.quaternion = np.array(pose[3:], dtype=float)
        self.velocity = np.zeros(3)
        self.angular_velocity = np.zeros(3)
        self.target = np.array(pose, dtype=float)

    def step(self, dt, measured_position, measured_quaternion):
        b = self.budget
        d = self.target[:3] - self.position
        self.velocity = _approach(d, self.velocity, b.velocity_mps / SQRT3,
                                  b.acceleration_mps2 / SQRT3, dt)
        snap = np.abs(d) <= np.abs(self.velocity) * dt + 1e-7
        slow = np.abs(self.velocity) <= b.acceleration_mps2 / SQRT3 * dt * 2
        self.position = np.where(snap & slow, self.target[:3], self.position + self.velocity * dt)
        self.velocity = np.where(snap & slow, 0.0, self.velocity)
        self._step_rotation(dt)
        self._leash(measured_position, measured_quaternion)

    def brake(self) -> None:
        """Re-targets to where the desired pose can stop under the budget: the loop's stop."""
        b = self.budget
        a = b.acceleration_mps2 / SQRT3
        stop = self.position + self.velocity * np.abs(self.velocity) / (2 * a)
        w = self.angular_velocity
        turn = w * _norm(w) / (2 * b.angular_acceleration_radps2)
        self.target = np.concatenate((stop, quat_mul(quat_from_rotvec(turn), self.quaternion)))

    @property
    def at_rest(self) -> bool:
        return _norm(self.velocity) < 1e-6 and _norm(self.angular_velocity) < 1e-5

    def _step_rotation(self, dt):
        b = self.budget
        e = rotvec_between(self.quaternion, self.target[3:])
        angle = _norm(e)
        if angle < 1e-6 and _norm(self.angular_velocity) < 1e-3:
            self.quaternion, self.angular_velocity = self.target[3:].copy(), np.zeros(3)
            return
        axis = e / angle if angle > 0 else e
        speed = min(b.angular_velocity_radps, math.sqrt(2 * b.angular_acceleration_radps2 * angle))
        change = _clip_norm(axis * speed - self.angular_velocity, b.angular_acceleration_radps2 * dt)
        self.angular_velocity = self.angular_velocity + change
        q = quat_mul(quat_from_rotvec(self.angular_velocity * dt), self.quaternion)
        self.quaternion = q / _norm(q)

    def _leash(self, position, quaternion):
        b = self.budget
        self.position = position + _clip_norm(self.position - position, b.leash_m)
        e = rotvec_between(quaternion, self.quaternion)
        if _norm(e) > b.leash_rad:
            q = quat_mul(quat_from_rotvec(_clip_norm(e, b.leash_rad)), quaternion)
            self.quaternion = q / _norm(q)


class JointOtg:
    """Desired joint positions walking toward `target` at `fraction` of the joint limits."""

    def __init__(self, q, fraction: float):
        self.q = np.array(q, dtype=float)
        self.velocity = np.zeros(7)
        self.target = self.q.copy()
        self.fraction = fraction

    def brake(self) -> None:
        a = DDQ_MAX_RADPS2 * self.fraction
        self.target = self.q + self.velocity * np.abs(self.velocity) / (2 * a)

    @property
    def at_rest(self) -> bool:
        return float(np.max(np.abs(self.velocity))) < 1e-6

    def step(self, dt):
        d = self.target - self.q
        self.velocity = _approach(d, self.velocity, DQ_MAX_RADPS * self.fraction,
                                  DDQ_MAX_RADPS2 * self.fraction, dt)
        snap = (np.abs(d) <= np.abs(self.velocity) * dt + 1e-7) & (
            np.abs(self.velocity) <= DDQ_MAX_RADPS2 * self.fraction * dt * 2)
        self.q = np.where(snap, self.target, self.q + self.velocity * dt)
        self.velocity = np.where(snap, 0.0, self.velocity)


@dataclass
class ArmKinematics:
    """What one controller step reads from MuJoCo (arm dofs only)."""
    q: np.ndarray
    dq: np.ndarray
    position: np.ndarray
    rotation: np.ndarray  # 3x3
    quaternion: np.ndarray  # xyzw
    jacobian: np.ndarray  # 6x7, [linear; angular]
    bias: np.ndarray  # gravity + Coriolis, Nm


class KinematicsReader:
    """Reads `ArmKinematics` of the site `site_id` and the arm `dofs`, into reused buffers."""

    def __init__(self, model, site_id, qadr, dofs):
        self.model, self.site_id, self.qadr, self.dofs = model, site_id, qadr, dofs
        self._jacp, self._jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        self._wxyz = np.zeros(4)

    def read(self, data) -> ArmKinematics:
        sid, dofs = self.site_id, self.dofs
        mujoco.mj_jacSite(self.model, data, self._jacp, self._jacr, sid)
        mujoco.mju_mat2Quat(self._wxyz, data.site_xmat[sid])
        w, x, y, z = self._wxyz
        quaternion = np.array((-x, -y, -z, -w) if w < 0 else (x, y, z, w))
        jacobian = np.concatenate((self._jacp[:, dofs], self._jacr[:, dofs]))
        return ArmKinematics(
            q=data.qpos[self.qadr], dq=data.qvel[dofs], position=data.site_xpos[sid].copy(),
            rotation=data.site_xmat[sid].reshape(3, 3).copy(), quaternion=quaternion,
            jacobian=jacobian, bias=data.qfrc_bias[dofs])


_DAMPING_6 = 1e-4 * np.eye(6)


def cartesian_torque(k: ArmKinematics, otg: CartesianOtg, q_null, gains: ImpedanceGains):
    """Cartesian impedance around the OTG's desired pose and twist (the damping acts on the
    twist error, so the arm tracks a moving goal without a velocity lag), a nullspace pull
    toward `q_null`, gravity and Coriolis compensated."""
    kt, kr = gains.translational_n_per_m, gains.rotational_nm_per_rad
    dt, dr = (2 * gains.damping_scale * math.sqrt(x) for x in (kt, kr))
    twist = k.jacobian @ k.dq
    e_rot = rotvec_between(k.quaternion, otg.quaternion)
    force = np.concatenate((
        kt * (otg.position - k.position) + dt * (otg.velocity - twist[:3]),
        kr * e_rot + dr * (otg.angular_velocity - twist[3:])))
    tau = k.jacobian.T @ force
    kn = gains.nullspace_nm_per_rad
    j = k.jacobian
    tau0 = kn * (q_null - k.q) - 2 * math.sqrt(kn) * k.dq
    # (I - J^T J^T+) tau0, with a damped J^T+ = (J J^T + lambda I)^-1 J.
    tau += tau0 - j.T @ np.linalg.solve(j @ j.T + _DAMPING_6, j @ tau0)
    return tau + k.bias


def joint_torque(k: ArmKinematics, q_d, gains: ImpedanceGains):
    return (np.asarray(gains.joint_nm_per_rad) * (q_d - k.q)
            - np.asarray(gains.joint_damping_nms_per_rad) * k.dq + k.bias)
