"""Operational-space pose control at torque level, as robosuite's OSC_POSE used by LIBERO.

The controller is health-blind on purpose: it computes the torques a healthy arm would need
(task-space PD through the operational-space inertia, gravity and Coriolis compensation, a
nullspace pull towards the home posture). The actuators then scale them by each joint's
health, so a weak motor sags and a locked joint ignores them.
"""

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class OSCGains:
    """robosuite's OSC_POSE defaults: kp 150, critical damping, nullspace kp 10."""

    kp: float = 150.0
    damping_ratio: float = 1.0
    nullspace_kp: float = 10.0

    @property
    def kd(self) -> float:
        return 2.0 * np.sqrt(self.kp) * self.damping_ratio

    @property
    def nullspace_kd(self) -> float:
        return 2.0 * np.sqrt(self.nullspace_kp)


def full_inertia(model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
    """Dense joint-space inertia; ``mj_fullM`` takes ``data`` since MuJoCo 3.4, ``data.qM`` before."""
    if hasattr(data, "qM"):
        mujoco.mj_fullM(model, out, data.qM)
    else:
        mujoco.mj_fullM(model, data, out)


def orientation_error(desired: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Small-angle rotation vector taking ``current`` to ``desired`` (3x3 rotation matrices)."""
    # 0.5 * sum_i current[:, i] x desired[:, i], written out: np.cross costs ~40 us per call.
    a = current @ desired.T
    return 0.5 * np.array([a[1, 2] - a[2, 1], a[2, 0] - a[0, 2], a[0, 1] - a[1, 0]])


class OperationalSpaceController:
    """Torques driving a site to a goal pose with the first ``num_joints`` dofs of the model."""

    def __init__(
        self,
        model: mujoco.MjModel,
        site: str,
        home_qpos: np.ndarray,
        torque_limits: np.ndarray,
        gains: OSCGains = OSCGains(),
    ) -> None:
        self.model = model
        self.site_id = model.site(site).id
        self.num_joints = len(home_qpos)
        self.home_qpos = np.asarray(home_qpos, dtype=np.float64)
        self.torque_limits = np.asarray(torque_limits, dtype=np.float64)
        self.gains = gains
        self._jac = np.zeros((6, model.nv))
        self._mass = np.zeros((model.nv, model.nv))
        self._eye = np.eye(self.num_joints)

    def torques(self, data: mujoco.MjData, goal_pos: np.ndarray, goal_mat: np.ndarray) -> np.ndarray:
        """Joint torques (clipped to the motor limits) for the current state and goal."""
        n, g = self.num_joints, self.gains
        mujoco.mj_jacSite(self.model, data, self._jac[:3], self._jac[3:], self.site_id)
        jac = self._jac[:, :n]
        full_inertia(self.model, data, self._mass)
        mass = self._mass[:n, :n]
        mass_inv_jac_t = np.linalg.solve(mass, jac.T)
        # Operational-space inertia, lightly damped so it stays bounded near singular postures.
        task_inertia = np.linalg.inv(jac @ mass_inv_jac_t + 1e-6 * self._eye[:6, :6])

        qvel = data.qvel[:n]
        twist = jac @ qvel
        pos_err = goal_pos - data.site_xpos[self.site_id]
        ori_err = orientation_error(goal_mat, data.site_xmat[self.site_id].reshape(3, 3))
        desired_acc = g.kp * np.concatenate([pos_err, ori_err]) - g.kd * twist
        tau = jac.T @ (task_inertia @ desired_acc) + data.qfrc_bias[:n]

        # Nullspace: pull towards the home posture without disturbing the task.
        dyn_jac_inv = mass_inv_jac_t @ task_inertia
        nullspace = self._eye - jac.T @ dyn_jac_inv.T
        posture = mass @ (g.nullspace_kp * (self.home_qpos - data.qpos[:n]) - g.nullspace_kd * qvel)
        tau += nullspace @ posture
        return np.clip(tau, -self.torque_limits, self.torque_limits)
