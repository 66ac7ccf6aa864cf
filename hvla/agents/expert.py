"""A scripted pick-and-place expert with privileged state, health-aware or health-blind.

It emits the same 7-D eef-delta actions a policy would, by proportional control towards the
Cartesian waypoints its planner (:mod:`hvla.agents.planner`) chose for the episode: above the
grasp point, the grasp (close), a lift, above the plate, the release (open), a retreat. The
health-aware expert plans with the degraded arm; the health-blind one runs the nominal plan.
"""

import dataclasses
import json
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import TransformedEnv

from hvla.agents import planner
from hvla.agents.planner import GRIPPER_CLOSE, GraspCandidate, Plan, Waypoint, WaypointPlanner, rotation_error
from hvla.envs.arm_env import DegradedArmEnv
from hvla.envs.sim import POSITION_SCALE, ROTATION_SCALE, Simulation
from hvla.health import NUM_JOINTS
from hvla.keys import ACTION_KEY


@dataclass
class ExpertConfig:
    health_aware: bool = True
    #: Proportional gains from pose error to action units.
    position_gain: float = 3.0
    rotation_gain: float = 2.0
    #: Candidate rim angles (around the bowl, 0 = +x), tilts of the hand and carry heights (TCP above the
    #: bowl's base), in preference order.
    rim_angles: tuple[float, ...] = tuple(np.deg2rad([-90, 90, -135, -45, 135, 45, 180, 0]))
    tilts: tuple[float, ...] = tuple(np.deg2rad([0, 25, -25, 45]))
    lifts: tuple[float, ...] = (0.12, 0.07, 0.18)
    #: Share of the controller's corrective torque a weak joint may spend on holding up its sag.
    torque_margin: float = 0.5
    ik_tolerance: float = 0.006
    joint_path_points: int = 3
    #: A waypoint also counts as reached once the TCP has come less than ``stall_progress`` (m)
    #: closer to it over the last ``stall_window`` steps: a weak joint that cannot get there
    #: moves on soon instead of waiting out ``max_steps``. Waiting is a pause that a policy
    #: reading one frame cannot imitate (the frames repeat, the labels do not); None disables it.
    stall_window: int | None = 4
    stall_progress: float = 0.0005
    #: Steps at a waypoint before the stall rule applies (a weak arm starts slowly).
    stall_after: int = 12
    #: The health-aware expert scales ``rotation_gain`` by the lowest health among these joints:
    #: a weak wrist turns the hand slowly, and chasing the orientation error at the full gain
    #: saturates the rotation commands, which the controller then spreads over the other joints,
    #: dragging the hand off its path. Only the wrist J5 by default: the expert solves J4 and J6
    #: at every level either way, and their scaled demonstrations are harder to imitate
    #: (``docs/data.md``). () keeps the gain fixed.
    rotation_gain_joints: tuple[int, ...] = (5,)
    #: When the checks reject the preferred (first) candidate, rehearse it in the simulation (state
    #: saved and restored; built-in scene only) and keep it if the rehearsal succeeds. The checks
    #: are conservative: at J5 w=0.9 they reject the nominal grasp, which the controller executes,
    #: and without the rehearsal the expert switches to a turned grasp from another side that a
    #: policy sees in a few demonstrations only (``docs/data.md``).
    rehearse_preferred_plan: bool = True
    #: While carrying, the expert aims the bowl rather than the hand: when the bowl sits more than
    #: ``slip_deadband`` (m, in xy) off where the plan put it in the hand, the carry and release
    #: targets shift by the excess, so a bowl that slid in the grasp still lands on the plate's
    #: centre (LIBERO's On wants it within 3 cm). Farther off than ``slip_limit``, the bowl is not
    #: in the hand and nothing shifts.
    slip_deadband: float = 0.01
    slip_limit: float = 0.05
    #: Plan again (once) if the bowl has moved more than this (m) since the plan was made without
    #: the arm touching it: a bowl resting unsteadily (LIBERO's on the ramekin) is still settling
    #: when the episode starts. None never does. The check runs from the arrival above the grasp
    #: until the fingers close, and only on a bowl at rest (its fastest point slower than
    #: ``bowl_rest_speed``, m/s): a bowl still moving (one that hops off the table as the episode
    #: starts) would be planned for where it will not stay.
    replan_after_bowl_moves: float | None = 0.005
    bowl_rest_speed: float = 0.02


def _code_digest() -> str:
    """Eight hex digits naming the expert's code: this module and its planner's, as the files are now."""
    source = b"".join(Path(path).read_bytes() for path in (__file__, planner.__file__))
    return f"{zlib.crc32(source):08x}"


def expert_version(config: ExpertConfig | None = None) -> str:
    """Eight hex digits naming the expert, its configuration and its code: caches of recorded and
    evaluated episodes are keyed by it, so changing a rule of the expert (a field of ``ExpertConfig``
    or a line of the expert's or the planner's module) records and plays afresh."""
    fields = dataclasses.asdict(config or ExpertConfig())
    identity = {"config": fields, "code": _code_digest()}
    return f"{zlib.crc32(json.dumps(identity, sort_keys=True, default=float).encode()):08x}"


class ScriptedExpert:
    """Drives a simulation (our suite's or LIBERO's) through one pick-and-place; call :meth:`reset` per episode.

    :meth:`reset` plans with a :class:`~hvla.agents.planner.WaypointPlanner` (which rehearses with
    this expert), then :meth:`act` follows the plan's waypoints, one action per step.
    """

    def __init__(self, sim: Simulation, config: ExpertConfig | None = None) -> None:
        self.sim = sim
        self.config = config or ExpertConfig()
        self.planner = WaypointPlanner(sim, self.config)
        self._plan: Plan | None = None
        self._waypoints: list[Waypoint] = []
        self._index = 0
        self._steps_here = 0
        self._held = 0
        self._distances: list[float] = []
        self._rotation_gain = self.config.rotation_gain
        self._bowl_offset = np.zeros(3)
        self._planned_bowl = np.zeros(3)
        self._grasp_index = 0
        self._may_replan = False
        self._bowl_touched = False

    @property
    def plan(self) -> GraspCandidate | None:
        """The candidate plan of this episode (None before the first :meth:`reset`)."""
        return None if self._plan is None else self._plan.candidate

    @property
    def plan_feasible(self) -> bool:
        """Whether the plan passed the planner's checks or its rehearsal."""
        return self._plan is not None and self._plan.feasible

    def reset(self) -> None:
        """Plan the episode from the current (just reset) simulation state and start following it."""
        health = self.sim.health if self.config.health_aware else np.ones(NUM_JOINTS)
        joints = list(self.config.rotation_gain_joints)
        self._rotation_gain = self.config.rotation_gain * (float(health[joints].min()) if joints else 1.0)
        self._may_replan = False  # a rehearsal inside the planning follows its plan as planned
        self._replan()
        self._may_replan = self.config.replan_after_bowl_moves is not None

    def _replan(self) -> None:
        self._plan = self.planner.plan(rehearsal=self)
        self.follow(self._plan.waypoints, self._plan.bowl_offset)

    def follow(self, waypoints: list[Waypoint], bowl_offset: np.ndarray) -> None:
        """Start acting towards the first of ``waypoints``, planned from the bowl as it is now, with the grasped bowl's
        origin at ``bowl_offset`` from the TCP."""
        self._waypoints, self._bowl_offset = waypoints, bowl_offset
        self._index, self._steps_here, self._held, self._distances = 0, 0, 0, []
        self._planned_bowl = self.sim.data.xpos[self.sim.target_body].copy()
        self._grasp_index = next((i for i, w in enumerate(waypoints) if w.gripper == GRIPPER_CLOSE), len(waypoints))
        self._bowl_touched = False

    @property
    def done(self) -> bool:
        return self._index >= len(self._waypoints)

    def act(self) -> np.ndarray:
        """The next action, in [-1, 1]^7."""
        data, site = self.sim.data, self.sim.tcp_site
        if self.done:
            waypoint = self._waypoints[-1]
        else:
            waypoint = self._waypoints[self._index]
        target = waypoint.position - self._slip() if waypoint.carrying else waypoint.position
        error = target - data.site_xpos[site]
        action = np.zeros(7)
        action[:3] = np.clip(self.config.position_gain * error / POSITION_SCALE, -1, 1)
        rotation = rotation_error(waypoint.rotation, data.site_xmat[site].reshape(3, 3))
        action[3:6] = np.clip(self._rotation_gain * rotation / ROTATION_SCALE, -1, 1)
        action[6] = waypoint.gripper
        if not self.done:
            self._advance(float(np.linalg.norm(error)), waypoint)
        return action

    def _advance(self, distance: float, waypoint: Waypoint) -> None:
        self._steps_here += 1
        approaching = self._index < self._grasp_index
        if approaching and not self._bowl_touched:
            self._bowl_touched = self.planner.arm_touches_bowl()
        if approaching and self._index >= 1 and self._bowl_moved():
            self._may_replan = False
            self._replan()
            return
        self._distances.append(distance)
        arrived = distance < waypoint.tolerance or self._steps_here >= waypoint.max_steps or self._stalled()
        if arrived:
            self._held += 1
        if arrived and self._held > waypoint.hold_steps:
            self._index += 1
            self._steps_here, self._held, self._distances = 0, 0, []

    def _bowl_moved(self) -> bool:
        """Whether the bowl has moved on its own since the plan and come to rest, so the episode's plan is made again."""
        if not self._may_replan or self._bowl_touched:
            return False
        moved = (
            np.linalg.norm(self.sim.data.xpos[self.sim.target_body] - self._planned_bowl) > self.config.replan_after_bowl_moves
        )
        return bool(moved and self.planner.bowl_speed() < self.config.bowl_rest_speed)

    def _slip(self) -> np.ndarray:
        """How far (xy) the bowl sits off its planned place in the hand, less the dead band; zero when it is not in the hand."""
        slip = self.sim.data.xpos[self.sim.target_body] - self.sim.data.site_xpos[self.sim.tcp_site] - self._bowl_offset
        slip[2] = 0.0
        size = float(np.linalg.norm(slip))
        if size <= self.config.slip_deadband or size > self.config.slip_limit:
            return np.zeros(3)
        return slip * (1.0 - self.config.slip_deadband / size)

    def _stalled(self) -> bool:
        window = self.config.stall_window
        if window is None or len(self._distances) <= max(window, self.config.stall_after):
            return False
        return self._distances[-window - 1] - self._distances[-1] < self.config.stall_progress


class ExpertPolicy(TensorDictModuleBase):
    """The expert as a TorchRL policy for ``env.rollout`` / collectors: writes ``"action"``.

    It reads privileged state from the env's simulation, so it must live in the same process
    as the env (one expert per worker, never across a ``ParallelEnv``). It replans whenever the
    env has just been reset.
    """

    in_keys: list = []
    out_keys: list = [ACTION_KEY]

    def __init__(self, env: "DegradedArmEnv | TransformedEnv", config: ExpertConfig | None = None) -> None:
        super().__init__()
        self.env = env.base_env if isinstance(env, TransformedEnv) else env
        self.expert = ScriptedExpert(self.env.sim, config)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.env.elapsed_steps == 0:
            self.expert.reset()
        tensordict.set(ACTION_KEY, torch.as_tensor(self.expert.act(), dtype=torch.float32))
        return tensordict
