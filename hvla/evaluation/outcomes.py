"""Where a pick-and-place episode ended: the kind of a failure, from the target object's path and the hand's.

Success alone does not say why an episode failed. :func:`episode_outcome` reads a rollout played
with :class:`~hvla.envs.refine.PrivilegedState` (the target object's and its support's positions
at every step) and the observation state (the hand's position) and names what happened:

- ``success``: the task's goal was met;
- ``knocked down``: never lifted, and it fell ``KNOCKED_M`` below where it started (pushed off the
  ramekin or box it stood on before the fingers closed on it);
- ``never lifted``: the object never rose ``LIFTED_M`` above where it started, nor fell (a missed
  grasp, or the hand went elsewhere);
- ``lost``: it was lifted, but at the end it is out of the hand and away from the support;
- ``held over the support``: at the end it is in the hand, within ``NEAR_SUPPORT_M`` (xy) of the
  support's centre, not set down (the placement the policy did not finish);
- ``held elsewhere``: in the hand, away from the support;
- ``left on the support``: out of the hand near the support without the goal being met (e.g. on
  the rim).

:class:`OracleRelease` asks what an earlier release would give: played over it, an episode opens
the gripper once the lifted object is low over its support, whatever the policy commands.
"""

from dataclasses import dataclass

import numpy as np
from tensordict import TensorDictBase
from torchrl.envs import Transform

from hvla.agents.planner import GRIPPER_OPEN
from hvla.data.relabel import GRIPPER_DIM
from hvla.envs.refine import PRIVILEGED_STATE_KEY
from hvla.keys import ACTION_KEY, STATE_KEY

#: How far above its start the object must rise to count as lifted (m).
LIFTED_M = 0.03
#: How far below its start an object that was never lifted must fall to count as knocked down (m).
KNOCKED_M = 0.01
#: Within this xy distance of the support's centre the object is over the support (m).
NEAR_SUPPORT_M = 0.10
#: The object is in the hand at the end when within this distance of it (m) and at least ``RAISED_M``
#: above where it started (off the table it stood on).
IN_HAND_M = 0.08
RAISED_M = 0.01

OUTCOMES = ("success", "knocked down", "never lifted", "lost", "held over the support", "held elsewhere", "left on the support")


@dataclass(frozen=True)
class EpisodeOutcome:
    """One episode's outcome and the distances it was named from (metres, at the episode's last step)."""

    outcome: str
    #: The highest the object rose above where it started.
    lift_m: float
    #: The furthest the object fell below where it started.
    drop_m: float
    object_to_support_xy_m: float
    object_above_support_m: float
    hand_to_object_m: float


def episode_outcome(rollout: TensorDictBase) -> EpisodeOutcome:
    """The outcome of a [T] rollout with ``("next", PRIVILEGED_STATE_KEY)``, ``("next", STATE_KEY)`` and
    ``("next", "success")`` (an episode played over ``PrivilegedState``)."""
    if rollout.ndim != 1:
        raise ValueError(f"episode_outcome reads one episode, a [T] rollout; got batch size {tuple(rollout.batch_size)}")
    if ("next", *PRIVILEGED_STATE_KEY) not in rollout.keys(include_nested=True):
        raise KeyError(f"the rollout has no {('next', *PRIVILEGED_STATE_KEY)}: play it over hvla.envs.refine.PrivilegedState")
    privileged = np.concatenate([rollout[PRIVILEGED_STATE_KEY][:1].numpy(), rollout["next", *PRIVILEGED_STATE_KEY].numpy()])
    obj, support = privileged[:, 0:3], privileged[:, 3:6]
    hand = rollout["next", *STATE_KEY][-1, :3].numpy()
    lift = float(obj[:, 2].max() - obj[0, 2])
    drop = float(obj[0, 2] - obj[:, 2].min())
    to_support = float(np.linalg.norm(obj[-1, :2] - support[-1, :2]))
    above = float(obj[-1, 2] - support[-1, 2])
    to_hand = float(np.linalg.norm(hand - obj[-1]))
    if bool(rollout["next", "success"].any()):
        outcome = "success"
    elif lift < LIFTED_M:
        outcome = "knocked down" if drop >= KNOCKED_M else "never lifted"
    elif to_hand <= IN_HAND_M and obj[-1, 2] - obj[0, 2] >= RAISED_M:
        outcome = "held over the support" if to_support <= NEAR_SUPPORT_M else "held elsewhere"
    else:
        outcome = "left on the support" if to_support <= NEAR_SUPPORT_M else "lost"
    return EpisodeOutcome(outcome, lift, drop, to_support, above, to_hand)


class OracleRelease(Transform):
    """Opens the gripper, from the first step the object is raised (``RAISED_M``) and within ``radius``
    (m, xy) of its support's centre and ``height`` (m) above it, to the episode's end: a diagnostic that
    reads privileged state, so it goes over :class:`~hvla.envs.refine.PrivilegedState`, in one env."""

    def __init__(self, radius: float, height: float) -> None:
        if radius <= 0 or height <= 0:
            raise ValueError(f"OracleRelease needs radius > 0 and height > 0 (m), got {radius} and {height}")
        super().__init__(in_keys_inv=[ACTION_KEY], out_keys_inv=[ACTION_KEY])
        self.radius, self.height = radius, height
        self._start_height: float | None = None
        self._released = False

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._start_height, self._released = float(tensordict_reset[PRIVILEGED_STATE_KEY][2]), False
        return tensordict_reset

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict[PRIVILEGED_STATE_KEY].numpy()
        obj, support = state[0:3], state[3:6]
        low_over_support = np.linalg.norm(obj[:2] - support[:2]) <= self.radius and obj[2] - support[2] <= self.height
        self._released = self._released or (obj[2] - self._start_height >= RAISED_M and bool(low_over_support))
        if self._released:
            action = tensordict[ACTION_KEY].clone()
            action[..., GRIPPER_DIM] = GRIPPER_OPEN
            tensordict.set(ACTION_KEY, action)
        return tensordict
