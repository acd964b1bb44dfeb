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
# The `_q*` / `_rv*` helpers work on plain float tuples: a numpy call on a 3- or 4-vector costs
# about a microsecond of overhead, and the controller step makes dozens (docs/twin.md, "The
# twin's physics cost").

def _qmul(a, b) -> tuple:
    """a ⊗ b (apply b, then a)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def _qrot(x, y, z) -> tuple:
    """The quaternion of rotation vector (x, y, z)."""
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return (0.0, 0.0, 0.0, 1.0)
    s = math.sin(angle / 2) / angle
    return (x * s, y * s, z * s, math.cos(angle / 2))


def _rvbetween(q_from, q_to) -> tuple:
    """The base-frame rotation vector taking `q_from` to `q_to`, angle in [0, pi]."""
    fx, fy, fz, fw = q_from
    x, y, z, w = _qmul(q_to, (-fx, -fy, -fz, fw))
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (0.0, 0.0, 0.0)
    k = 2.0 * math.atan2(s, w) / s
    return (x * k, y * k, z * k)


def _qunit(q) -> tuple:
    x, y, z, w = q
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return (x / n, y / n, z / n, w / n)


def _norm3(x, y, z) -> float:
    return math.sqrt(x * x + y * y + z * z)


def _clip3(x, y, z, limit) -> tuple:
    n = _norm3(x, y, z)
    if n <= limit:
        return (x, y, z)
    k = limit / n
    return (x * k, y * k, z * k)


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


def _approach(distance: float, velocity: float, v_max: float, a_max: float, dt: float) -> float:
    """Velocity after one step of a time-optimal approach to `distance` away, on one axis."""
    goal = math.copysign(min(v_max, math.sqrt(2.0 * a_max * abs(distance))), distance)
    return velocity + min(max(goal - velocity, -a_max * dt), a_max * dt)


def _axis_step(position: float, target: float, velocity: float, v_max: float, a_max: float,
               dt: float) -> tuple[float, float]:
    """(position, velocity) after one step on one axis: `_approach`, then a snap onto the
    target once it is within the step and the velocity is within two steps' braking."""
    d = target - position
    velocity = _approach(d, velocity, v_max, a_max, dt)
    if abs(d) <= abs(velocity) * dt + 1e-7 and abs(velocity) <= a_max * dt * 2:
        return target, 0.0
    return position + velocity * dt, velocity


class CartesianOtg:
    """The desired pose (xyz m, quaternion xyzw) walking toward `target` under the budget.
    Its state lives in float tuples, read by `cartesian_torque` through the properties below."""

    def __init__(self, pose, budget: Budget):
        self.budget = budget
        self._p = tuple(float(x) for x in pose[:3])
        self._q = tuple(float(x) for x in pose[3:])
        self._v, self._w = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        self.target = np.array(pose, dtype=float)

    @property
    def position_m(self) -> tuple[float, float, float]:
        return self._p

    @property
    def quaternion_xyzw(self) -> tuple[float, float, float, float]:
        return self._q

    @property
    def velocity_mps(self) -> tuple[float, float, float]:
        return self._v

    @property
    def angular_velocity_radps(self) -> tuple[float, float, float]:
        return self._w

    def step(self, dt, measured_position, measured_quaternion):
        b = self.budget
        v_max, a_max = b.velocity_mps / SQRT3, b.acceleration_mps2 / SQRT3
        t = self.target.tolist()
        p, v = zip(*(_axis_step(self._p[i], t[i], self._v[i], v_max, a_max, dt)
                     for i in range(3)))
        self._p, self._v = p, v
        self._step_rotation(dt, tuple(t[3:]))
        self._leash(tuple(measured_position.tolist()), tuple(measured_quaternion.tolist()))

    def brake(self) -> None:
        """Re-targets to where the desired pose can stop under the budget: the loop's stop."""
        b = self.budget
        a = b.acceleration_mps2 / SQRT3
        stop = [p + v * abs(v) / (2 * a) for p, v in zip(self._p, self._v)]
        n = _norm3(*self._w)
        turn = _qrot(*(w * n / (2 * b.angular_acceleration_radps2) for w in self._w))
        self.target = np.array(stop + list(_qmul(turn, self._q)))

    @property
    def at_rest(self) -> bool:
        return _norm3(*self._v) < 1e-6 and _norm3(*self._w) < 1e-5

    def _step_rotation(self, dt, target_q):
        b = self.budget
        e = _rvbetween(self._q, target_q)
        angle = _norm3(*e)
        if angle < 1e-6 and _norm3(*self._w) < 1e-3:
            self._q, self._w = target_q, (0.0, 0.0, 0.0)
            return
        axis = tuple(x / angle for x in e) if angle > 0 else e
        speed = min(b.angular_velocity_radps, math.sqrt(2 * b.angular_acceleration_radps2 * angle))
        change = _clip3(*(a * speed - w for a, w in zip(axis, self._w)),
                        b.angular_acceleration_radps2 * dt)
        self._w = tuple(w + c for w, c in zip(self._w, change))
        self._q = _qunit(_qmul(_qrot(*(w * dt for w in self._w)), self._q))

    def _leash(self, position, quaternion):
        b = self.budget
        off = _clip3(*(p - m for p, m in zip(self._p, position)), b.leash_m)
        self._p = tuple(m + o for m, o in zip(position, off))
        e = _rvbetween(quaternion, self._q)
        if _norm3(*e) > b.leash_rad:
            self._q = _qunit(_qmul(_qrot(*_clip3(*e, b.leash_rad)), quaternion))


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
        f = self.fraction
        q, velocity = zip(*(_axis_step(qi, ti, vi, v_max * f, a_max * f, dt)
                            for qi, ti, vi, v_max, a_max in zip(
                                self.q.tolist(), self.target.tolist(), self.velocity.tolist(),
                                DQ_MAX_RADPS.tolist(), DDQ_MAX_RADPS2.tolist())))
        self.q, self.velocity = np.array(q), np.array(velocity)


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
    """Reads `ArmKinematics` of the site `site_id` and the arm `dofs` of `data`, into reused
    buffers. `data`'s arrays are bound once: each attribute access of an MjData array builds a
    new numpy view, microseconds at 1 kHz."""

    def __init__(self, model, data, site_id, qadr, dofs):
        self.model, self.data, self.site_id = model, data, site_id
        self._jacp, self._jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        self._wxyz = np.zeros(4)
        self._qpos, self._qvel, self._bias = data.qpos, data.qvel, data.qfrc_bias
        self._xpos, self._xmat = data.site_xpos[site_id], data.site_xmat[site_id]
        self._q, self._v = _index(qadr), _index(dofs)

    def read(self) -> ArmKinematics:
        v = self._v
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site_id)
        mujoco.mju_mat2Quat(self._wxyz, self._xmat)
        w, x, y, z = self._wxyz.tolist()
        quaternion = np.array((-x, -y, -z, -w) if w < 0 else (x, y, z, w))
        return ArmKinematics(
            q=self._qpos[self._q].copy(), dq=self._qvel[v].copy(), position=self._xpos.copy(),
            rotation=self._xmat.reshape(3, 3).copy(), quaternion=quaternion,
            jacobian=np.concatenate((self._jacp[:, v], self._jacr[:, v])),
            bias=self._bias[v].copy())


def _index(indices):
    """A slice where `indices` run contiguously (the arm's come first in the model: scene.py),
    else the index array."""
    first = int(indices[0])
    if list(indices) == list(range(first, first + len(indices))):
        return slice(first, first + len(indices))
    return np.asarray(indices)


_DAMPING_6 = 1e-4 * np.eye(6)


def cartesian_torque(k: ArmKinematics, otg: CartesianOtg, q_null, gains: ImpedanceGains):
    """Cartesian impedance around the OTG's desired pose and twist (the damping acts on the
    twist error, so the arm tracks a moving goal without a velocity lag), a nullspace pull
    toward `q_null`, gravity and Coriolis compensated."""
    kt, kr = gains.translational_n_per_m, gains.rotational_nm_per_rad
    dt, dr = (2 * gains.damping_scale * math.sqrt(x) for x in (kt, kr))
    j = k.jacobian
    twist = (j @ k.dq).tolist()
    p, v, w = otg.position_m, otg.velocity_mps, otg.angular_velocity_radps
    e_rot = _rvbetween(k.quaternion.tolist(), otg.quaternion_xyzw)
    position = k.position.tolist()
    force = np.array(
        [kt * (p[i] - position[i]) + dt * (v[i] - twist[i]) for i in range(3)]
        + [kr * e_rot[i] + dr * (w[i] - twist[3 + i]) for i in range(3)])
    tau = j.T @ force
    kn = gains.nullspace_nm_per_rad
    tau0 = kn * (q_null - k.q) - 2 * math.sqrt(kn) * k.dq
    # (I - J^T J^T+) tau0, with a damped J^T+ = (J J^T + lambda I)^-1 J. J J^T + lambda I is
    # symmetric positive definite: MuJoCo's Cholesky solves it without numpy.linalg's overhead.
    a = j @ j.T + _DAMPING_6
    mujoco.mju_cholFactor(a, 0.0)
    y = np.empty(6)
    mujoco.mju_cholSolve(y, a, j @ tau0)
    tau += tau0 - j.T @ y
    return tau + k.bias


def joint_torque(k: ArmKinematics, q_d, gains: ImpedanceGains):
    return (np.asarray(gains.joint_nm_per_rad) * (q_d - k.q)
            - np.asarray(gains.joint_damping_nms_per_rad) * k.dq + k.bias)
