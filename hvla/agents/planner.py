"""The scripted expert's planner: the waypoints of one pick-and-place for a simulation and its health.

For each candidate plan (grasp point on the rim, gripper tilt, lift height) the health-aware
planner solves inverse kinematics for every waypoint inside the *shrunk* joint ranges, checks
that every weak joint can hold those postures against gravity and that neither the arm nor the
bowl it carries runs into the scene along the joint-space path between the IK solutions (the
cabinet, drawer, stove and boxes of LIBERO's layouts), and takes the first plan that passes,
as that path (through intermediate Cartesian waypoints), so the arm never asks a degraded joint
for what it cannot do. When the checks reject the nominal (first) plan, it rehearses that plan
in the simulation and keeps it if it succeeds: the checks are conservative, and the nominal
grasp is the one a policy already knows. The health-blind planner plans the same way for a
healthy arm. :mod:`hvla.agents.expert` follows the plan.
"""

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import mujoco
import numpy as np

from hvla.envs.arm_env import MAX_EPISODE_STEPS
from hvla.envs.controller import full_inertia
from hvla.envs.sim import POSITION_SCALE, ROTATION_SCALE, ArmSim, Simulation, quat_to_axis_angle
from hvla.health import NUM_JOINTS

if TYPE_CHECKING:
    from hvla.agents.expert import ExpertConfig

GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0
#: What a rehearsal saves and restores: everything the next physics step depends on.
_SIM_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
#: Deeper interpenetration (m) of the arm or the carried bowl with the scene is a collision; shallower is resting contact.
COLLISION_DEPTH = 0.003


@dataclass(frozen=True)
class Waypoint:
    """A TCP goal pose, the gripper command while going there, and when to move on."""

    position: np.ndarray
    rotation: np.ndarray
    gripper: float
    tolerance: float = 0.01
    max_steps: int = 40
    hold_steps: int = 0
    #: The bowl is in the hand (lift, carry, lowering onto the plate).
    carrying: bool = False


@dataclass(frozen=True)
class GraspCandidate:
    """One way to do the task: where on the rim to grasp, how to tilt the hand, how high to carry."""

    rim_angle: float
    tilt: float
    lift: float


@dataclass(frozen=True)
class Plan:
    """The waypoints to follow, the candidate they come from, whether it passed the checks (or its
    rehearsal; an infeasible plan is the candidate that came closest), and where the bowl's origin
    is planned to sit relative to the TCP once grasped (world frame)."""

    waypoints: list[Waypoint]
    candidate: GraspCandidate
    feasible: bool
    bowl_offset: np.ndarray


class Follower(Protocol):
    """What rehearses a plan: follows waypoints in the simulation, one action per step."""

    def follow(self, waypoints: list[Waypoint], bowl_offset: np.ndarray) -> None: ...

    def act(self) -> np.ndarray: ...


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, axis / np.linalg.norm(axis), angle)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def rotation_error(goal: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Rotation vector (world frame) taking ``current`` to ``goal``."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (goal @ current.T).ravel())
    return quat_to_axis_angle(quat)


class WaypointPlanner:
    """Plans one pick-and-place in ``sim`` (our suite's or LIBERO's) from its current state."""

    #: The index of the grasp waypoint in :meth:`_waypoints_for`'s list.
    _GRASP = 1

    def __init__(self, sim: Simulation, config: "ExpertConfig") -> None:
        self.sim = sim
        self.config = config
        self._scratch: mujoco.MjData | None = None
        self._arm_bodies: np.ndarray | None = None
        self._finger_bodies: np.ndarray | None = None

    def plan(self, rehearsal: Follower | None = None) -> Plan:
        """Plan from the current (just reset) simulation state; ``rehearsal`` plays a rejected nominal plan."""
        sim = self.sim
        if sim.target_body is None:
            raise ValueError(f"the scripted expert picks a bowl and places it on a plate; task {sim.task_id}'s goal is not one On(...)")
        if self._scratch is None or self._scratch.model is not sim.model:  # LIBERO's hard reset rebuilds the model
            self._scratch = mujoco.MjData(sim.model)
            self._arm_bodies = _subtree(sim.model, sim.model.jnt_bodyid[list(sim.model.jnt_qposadr).index(0)])
            self._finger_bodies = _finger_bodies(sim.model, self._arm_bodies)
        self._scratch.mocap_pos[:], self._scratch.mocap_quat[:] = sim.data.mocap_pos, sim.data.mocap_quat
        health = sim.health if self.config.health_aware else np.ones(NUM_JOINTS)
        ranges = sim.joint_ranges(health)
        rehearse = rehearsal is not None and self.config.health_aware and self.config.rehearse_preferred_plan
        bowl = sim.data.xpos[sim.target_body]
        fallback: tuple[float, list[Waypoint], GraspCandidate] | None = None
        for index, candidate in enumerate(self.candidates()):
            waypoints = self._waypoints_for(candidate)
            bowl_offset = bowl - waypoints[self._GRASP].position
            residual, postures = self._solve_path(waypoints, ranges, give_up=self.config.ik_tolerance)
            if residual < self.config.ik_tolerance and self._holds_against_gravity(postures, health):
                path = self._joint_path(waypoints, postures)
                checked = self._move_into_plan(waypoints[0], ranges) + path
                if not self._collides(checked, waypoints[self._GRASP].rotation, bowl_offset):
                    return Plan([waypoint for waypoint, _ in path], candidate, True, bowl_offset)
            if index == 0 and rehearse and self._rehearsal_succeeds(waypoints, bowl_offset, rehearsal):
                return Plan(waypoints, candidate, True, bowl_offset)
            if fallback is None or residual < fallback[0]:
                fallback = (residual, waypoints, candidate)
        _, waypoints, candidate = fallback
        return Plan(waypoints, candidate, False, bowl - waypoints[self._GRASP].position)

    def arm_touches_bowl(self) -> bool:
        """Whether the arm is in contact with the target bowl now (in the simulation, not the planner's scratch state)."""
        data = self.sim.data
        bodies = self.sim.model.geom_bodyid[data.contact.geom[: data.ncon]]
        return bool(((bodies == self.sim.target_body) & self._arm_bodies[bodies[:, ::-1]]).any())

    def bowl_speed(self) -> float:
        """How fast the target bowl's fastest point moves now (m/s): its origin's speed plus its spin times its rim radius."""
        model, bowl = self.sim.model, self.sim.target_body
        dof = model.jnt_dofadr[model.body_jntadr[bowl]]
        velocity = self.sim.data.qvel[dof : dof + 6]  # a free joint: linear, then angular
        return float(np.linalg.norm(velocity[:3]) + np.linalg.norm(velocity[3:]) * self.sim.grasp.bowl_rim_radius)

    def candidates(self) -> list[GraspCandidate]:
        """Every candidate plan, in preference order (the first is the nominal one)."""
        c = self.config
        return [GraspCandidate(a, t, h) for a in c.rim_angles for t in c.tilts for h in c.lifts]

    def _rehearsal_succeeds(self, waypoints: list[Waypoint], bowl_offset: np.ndarray, follower: Follower) -> bool:
        """Play ``waypoints`` from the current state for an episode's length; restore the state after."""
        sim = self.sim
        if not isinstance(sim, ArmSim):  # LIBERO's env keeps state outside MjData
            return False
        saved = np.empty(mujoco.mj_stateSize(sim.model, _SIM_STATE))
        mujoco.mj_getState(sim.model, sim.data, saved, _SIM_STATE)
        follower.follow(waypoints, bowl_offset)
        try:
            for _ in range(MAX_EPISODE_STEPS):
                if not sim.step(follower.act()):
                    return False
                if sim.success():
                    return True
            return False
        finally:
            mujoco.mj_setState(sim.model, sim.data, saved, _SIM_STATE)
            mujoco.mj_forward(sim.model, sim.data)

    def _waypoints_for(self, candidate: GraspCandidate) -> list[Waypoint]:
        data = self.sim.data
        bowl = data.xpos[self.sim.target_body].copy()
        bowl_up = data.xmat[self.sim.target_body].reshape(3, 3)[:, 2]
        plate = data.xpos[self.sim.plate_body].copy()
        home = data.site_xmat[self.sim.tcp_site].reshape(3, 3).copy()
        radial = np.array([np.cos(candidate.rim_angle), np.sin(candidate.rim_angle), 0.0])
        # Turn the hand about the vertical so that the fingers close across the rim (radially),
        # by the smaller of the two turns that do it.
        finger_axis = home[:, self.sim.finger_axis]
        yaw = np.arctan2(radial[1], radial[0]) - np.arctan2(finger_axis[1], finger_axis[0])
        yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2
        grasp_rotation = _rotation_about(np.array([0, 0, 1.0]), yaw) @ home
        tangent = np.cross([0, 0, 1.0], radial)
        grasp_rotation = _rotation_about(tangent, candidate.tilt) @ grasp_rotation

        # The grasp point on the bowl as it stands (tilted or not): along its own axis and radially out.
        geometry = self.sim.grasp
        outward = radial - (radial @ bowl_up) * bowl_up
        outward /= np.linalg.norm(outward)
        height = geometry.bowl_height - geometry.grasp_depth
        grasp = bowl + outward * (geometry.bowl_rim_radius - geometry.grasp_inset) + bowl_up * height
        offset = grasp - bowl
        release = plate + offset
        release[2] = plate[2] + geometry.plate_height + 0.02 + height
        up = np.array([0.0, 0.0, 1.0])
        carry = max(bowl[2] + candidate.lift, grasp[2] + 0.06)
        above_grasp = grasp + up * 0.08
        return [
            Waypoint(above_grasp, grasp_rotation, GRIPPER_OPEN, 0.01, 60),
            Waypoint(grasp, grasp_rotation, GRIPPER_OPEN, 0.004, 30),
            Waypoint(grasp, grasp_rotation, GRIPPER_CLOSE, 1.0, 10, hold_steps=8),
            Waypoint(np.r_[grasp[:2], carry], grasp_rotation, GRIPPER_CLOSE, 0.015, 40, carrying=True),
            Waypoint(np.r_[release[:2], carry], grasp_rotation, GRIPPER_CLOSE, 0.012, 60, carrying=True),
            Waypoint(release, grasp_rotation, GRIPPER_CLOSE, 0.008, 30, carrying=True),
            Waypoint(release, grasp_rotation, GRIPPER_OPEN, 1.0, 8, hold_steps=6),
            Waypoint(release + up * 0.08, grasp_rotation, GRIPPER_OPEN, 0.02, 20),
        ]

    def _solve_path(
        self, waypoints: list[Waypoint], ranges: np.ndarray, give_up: float
    ) -> tuple[float, list[np.ndarray]]:
        """IK for each waypoint in turn (each seeded with the last): the worst pose residual and the postures.

        Stops at the first waypoint whose residual exceeds ``give_up``: that plan is out anyway.
        """
        q = self.sim.data.qpos[:NUM_JOINTS].copy()
        postures, worst = [], 0.0
        for waypoint in waypoints:
            q, residual = self._inverse_kinematics(waypoint.position, waypoint.rotation, q, ranges)
            postures.append(q)
            worst = max(worst, residual)
            if worst > give_up:
                break
        return worst, postures

    def _inverse_kinematics(
        self, position: np.ndarray, rotation: np.ndarray, q: np.ndarray, ranges: np.ndarray, iterations: int = 80
    ) -> tuple[np.ndarray, float]:
        """Damped least squares on the TCP pose, projected onto the joint ranges."""
        model, data, site = self.sim.model, self._scratch, self.sim.tcp_site
        data.qpos[:] = self.sim.data.qpos
        jac = np.zeros((6, model.nv))
        q = np.clip(q.copy(), ranges[:, 0], ranges[:, 1])
        residual = np.inf
        for _ in range(iterations):
            data.qpos[:NUM_JOINTS] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)  # the Jacobian reads cdof
            error = np.concatenate(
                [position - data.site_xpos[site], 0.3 * rotation_error(rotation, data.site_xmat[site].reshape(3, 3))]
            )
            previous, residual = residual, float(np.linalg.norm(error))
            if residual < 1e-4 or residual > 0.98 * previous:  # converged, or stuck against the limits
                break
            mujoco.mj_jacSite(model, data, jac[:3], jac[3:], site)
            j = jac[:, :NUM_JOINTS] * np.r_[np.ones(3), 0.3 * np.ones(3)][:, None]
            step = j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(6), error)
            q = np.clip(q + step, ranges[:, 0], ranges[:, 1])
        return q, residual

    def _holds_against_gravity(self, postures: list[np.ndarray], health: np.ndarray) -> bool:
        """Every posture can be held by the degraded motors under the (health-blind) controller.

        A motor at health h delivers h times the commanded torque, so of the gravity torque g the
        controller compensates only h g; the sag (1 - h) g must be made up by the controller's
        corrective term, itself scaled by h. That term is at most about kp (J^T Lambda) e_max with
        the largest pose error a single action can ask for (0.05 m, 0.5 rad). The command also
        saturates at the motor limit: g / h must stay below it.
        """
        model, data, site = self.sim.model, self._scratch, self.sim.tcp_site
        weak = health < 1.0
        if not weak.any():
            return True
        largest_error = np.r_[POSITION_SCALE * np.ones(3), ROTATION_SCALE * np.ones(3)]
        jac, mass = np.zeros((6, model.nv)), np.zeros((model.nv, model.nv))
        data.qvel[:] = 0
        for q in postures:
            data.qpos[:NUM_JOINTS] = q
            mujoco.mj_forward(model, data)
            gravity = np.abs(data.qfrc_bias[:NUM_JOINTS])
            mujoco.mj_jacSite(model, data, jac[:3], jac[3:], site)
            full_inertia(model, data, mass)
            j = jac[:, :NUM_JOINTS]
            task_inertia = np.linalg.inv(j @ np.linalg.solve(mass[:NUM_JOINTS, :NUM_JOINTS], j.T) + 1e-6 * np.eye(6))
            corrective = self.sim.osc_kp * np.abs(j.T @ task_inertia) @ largest_error
            sag = (1.0 - health) * gravity
            if np.any(sag[weak] > self.config.torque_margin * health[weak] * corrective[weak]):
                return False
            if np.any(gravity > health * self.sim.torque_limits):
                return False
        return True

    def _joint_path(self, waypoints: list[Waypoint], postures: list[np.ndarray]) -> list[tuple[Waypoint, np.ndarray]]:
        """Each waypoint with its posture, after the Cartesian poses (and postures) of joint-space
        interpolation from the previous one."""
        model, data, site = self.sim.model, self._scratch, self.sim.tcp_site
        path: list[tuple[Waypoint, np.ndarray]] = []
        previous = self.sim.data.qpos[:NUM_JOINTS].copy()
        for waypoint, q in zip(waypoints, postures, strict=True):
            if np.linalg.norm(waypoint.position - (path[-1][0].position if path else waypoint.position)) > 0.05:
                for fraction in np.linspace(0, 1, self.config.joint_path_points + 2)[1:-1]:
                    between = previous + fraction * (q - previous)
                    data.qpos[:NUM_JOINTS] = between
                    mujoco.mj_kinematics(model, data)
                    pose = data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy()
                    path.append((Waypoint(*pose, waypoint.gripper, 0.03, 15, carrying=waypoint.carrying), between))
            path.append((waypoint, q))
            previous = q
        return path

    def _move_into_plan(self, first: Waypoint, ranges: np.ndarray) -> list[tuple[Waypoint, np.ndarray]]:
        """Postures along the move from where the arm starts to the plan's first waypoint, for the collision check.

        The controller takes that move as a straight line (position and rotation), so the postures
        are the IK solutions of poses on it, each seeded with the last.
        """
        start = self.sim.data.site_xpos[self.sim.tcp_site].copy()
        start_rotation = self.sim.data.site_xmat[self.sim.tcp_site].reshape(3, 3).copy()
        turn = rotation_error(first.rotation, start_rotation)
        angle = float(np.linalg.norm(turn))
        q = self.sim.data.qpos[:NUM_JOINTS].copy()
        moves = []
        for fraction in np.linspace(0, 1, self.config.joint_path_points + 2)[1:-1]:
            rotation = _rotation_about(turn, fraction * angle) @ start_rotation if angle > 1e-9 else start_rotation
            pose = start + fraction * (first.position - start), rotation
            q, _ = self._inverse_kinematics(*pose, q, ranges)
            moves.append((Waypoint(*pose, first.gripper, first.tolerance, first.max_steps), q))
        return moves

    def _collides(self, path: list[tuple[Waypoint, np.ndarray]], grasp_rotation: np.ndarray, bowl_offset: np.ndarray) -> bool:
        """Whether the arm, or the bowl while it is carried (held as grasped), runs into the scene at a posture of ``path``.

        Contacts of the fingers with the target bowl, and of the carried bowl with the arm and the
        plate, are the task's own; the rest of the hand meeting the bowl before it is carried (a
        tilted palm landing on the rim, which holds the fingers above the wall) is not.
        """
        sim, model, data = self.sim, self.sim.model, self._scratch
        target, plate, arm, fingers = sim.target_body, sim.plate_body, self._arm_bodies, self._finger_bodies
        bowl_qpos = model.jnt_qposadr[model.body_jntadr[target]]
        bowl_pose = sim.data.qpos[bowl_qpos : bowl_qpos + 7].copy()
        # The bowl's pose in the hand's frame, constant while carried.
        bowl_in_hand = grasp_rotation.T @ bowl_offset, grasp_rotation.T @ sim.data.xmat[target].reshape(3, 3)
        data.qpos[:] = sim.data.qpos
        for waypoint, q in path:
            data.qpos[:NUM_JOINTS] = q
            data.qpos[bowl_qpos : bowl_qpos + 7] = bowl_pose
            if waypoint.carrying:
                mujoco.mj_kinematics(model, data)
                hand = data.site_xmat[sim.tcp_site].reshape(3, 3)
                quat = np.zeros(4)
                mujoco.mju_mat2Quat(quat, (hand @ bowl_in_hand[1]).ravel())
                data.qpos[bowl_qpos : bowl_qpos + 7] = np.r_[data.site_xpos[sim.tcp_site] + hand @ bowl_in_hand[0], quat]
            mujoco.mj_kinematics(model, data)
            mujoco.mj_collision(model, data)
            deep = data.contact.dist[: data.ncon] < -COLLISION_DEPTH
            bodies = model.geom_bodyid[data.contact.geom[: data.ncon]]
            on_arm, on_bowl = arm[bodies], bodies == target
            blocked = on_arm.any(axis=1) & ~on_arm.all(axis=1) & ~on_bowl.any(axis=1)
            if waypoint.carrying:
                blocked |= on_bowl.any(axis=1) & ~on_arm.any(axis=1) & ~(bodies == plate).any(axis=1)
            else:
                blocked |= on_bowl.any(axis=1) & (on_arm & ~fingers[bodies]).any(axis=1)
            if np.any(deep & blocked):
                return True
        return False


def _finger_bodies(model: mujoco.MjModel, arm: np.ndarray) -> np.ndarray:
    """A mask over bodies: the gripper's fingers, the arm's bodies moved by a joint that is not one of the arm's seven."""
    fingers = np.zeros(model.nbody, dtype=bool)
    for joint in range(model.njnt):
        body = model.jnt_bodyid[joint]
        if arm[body] and model.jnt_qposadr[joint] >= NUM_JOINTS:
            fingers |= _subtree(model, body)
    return fingers


def _subtree(model: mujoco.MjModel, root: int) -> np.ndarray:
    """A mask over bodies: ``root`` and its descendants."""
    inside = np.zeros(model.nbody, dtype=bool)
    inside[root] = True
    for body in range(root + 1, model.nbody):  # MuJoCo orders bodies parents first
        inside[body] = inside[model.body_parentid[body]]
    return inside
