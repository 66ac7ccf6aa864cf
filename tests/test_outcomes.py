"""Failure outcomes: where an episode's target object ended, named from its path and the hand's."""

import runpy
from pathlib import Path

import pandas as pd
import pytest
import torch
from tensordict import TensorDict

from hvla.configs import parse_config
from hvla.configs.failure_modes import FailureModesConfig
from hvla.envs.refine import PRIVILEGED_STATE_KEY
from hvla.evaluation.outcomes import OracleRelease, episode_outcome
from hvla.keys import ACTION_KEY, STATE_KEY

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
SUPPORT = (0.0, 0.2, 0.90)


def _rollout(object_path: list[tuple[float, float, float]], hand_end: tuple[float, float, float], success: bool = False):
    """A [T] rollout whose object moves along ``object_path`` (the first point: at the reset)."""
    steps = len(object_path) - 1
    privileged = torch.tensor([[*xyz, *SUPPORT, 0.0] for xyz in object_path])
    state = torch.zeros(steps, 8)
    state[-1, :3] = torch.tensor(hand_end)
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[-1] = success
    return TensorDict({PRIVILEGED_STATE_KEY: privileged[:-1],
                       "next": {PRIVILEGED_STATE_KEY: privileged[1:], STATE_KEY: state, "success": done}}, batch_size=[steps])


START = (0.3, 0.0, 0.90)
CARRIED = (0.01, 0.2, 0.95)


@pytest.mark.parametrize(("path", "hand", "success", "expected"), [
    ([START, CARRIED, (0.0, 0.2, 0.91)], (0.0, 0.2, 0.97), True, "success"),
    ([START, START, START], (0.0, 0.2, 1.0), False, "never lifted"),
    ([START, (0.31, 0.0, 0.885), (0.32, 0.0, 0.88)], (0.3, 0.0, 0.95), False, "knocked down"),
    ([START, CARRIED, (0.5, 0.0, 0.90)], (0.0, 0.2, 1.0), False, "lost"),
    ([START, CARRIED, CARRIED], (0.01, 0.2, 1.01), False, "held over the support"),
    ([START, (0.3, 0.0, 1.0), (0.3, 0.0, 1.0)], (0.3, 0.0, 1.06), False, "held elsewhere"),
    ([START, CARRIED, (0.06, 0.2, 0.92)], (0.0, 0.4, 1.1), False, "left on the support"),
])
def test_outcomes_name_where_the_object_ended(path, hand, success, expected):
    outcome = episode_outcome(_rollout(path, hand, success))
    assert outcome.outcome == expected
    assert outcome.lift_m == pytest.approx(max(z for _, _, z in path) - path[0][2])
    assert outcome.drop_m == pytest.approx(path[0][2] - min(z for _, _, z in path))


def test_an_outcome_needs_the_privileged_state_and_one_episode():
    rollout = _rollout([START, CARRIED], CARRIED)
    with pytest.raises(KeyError, match="PrivilegedState"):
        episode_outcome(rollout.exclude(("next", *PRIVILEGED_STATE_KEY)))
    with pytest.raises(ValueError, match="one episode"):
        episode_outcome(torch.stack([rollout, rollout]))


def test_the_oracle_release_opens_the_gripper_once_the_raised_object_is_low_over_its_support():
    oracle = OracleRelease(radius=0.025, height=0.05)
    oracle._reset(TensorDict(), TensorDict({PRIVILEGED_STATE_KEY: torch.tensor([*START, *SUPPORT, 0.0])}))
    closed = torch.tensor([0.1, 0.0, -0.2, 0.0, 0.0, 0.0, 1.0])

    def step(object_at):
        tensordict = TensorDict({PRIVILEGED_STATE_KEY: torch.tensor([*object_at, *SUPPORT, 0.0]), ACTION_KEY: closed.clone()})
        return oracle._inv_call(tensordict)[ACTION_KEY]

    assert torch.equal(step((0.0, 0.2, 0.90)), closed)  # over the support but never raised: not in the hand
    assert torch.equal(step((0.0, 0.2, 0.97)), closed)  # raised, but 7 cm above the support
    assert torch.equal(step((0.04, 0.2, 0.93)), closed)  # low, but 4 cm off its centre
    opened = step((0.01, 0.2, 0.93))
    assert opened[-1] == -1.0 and torch.equal(opened[:-1], closed[:-1])
    assert step((0.3, 0.0, 1.0))[-1] == -1.0  # open to the episode's end
    with pytest.raises(ValueError, match="radius > 0 and height > 0"):
        OracleRelease(radius=0.0, height=0.05)


def test_failure_modes_recipe_names_the_experts_episodes(tmp_path):
    out = tmp_path / "outcomes.csv"
    config = parse_config(FailureModesConfig, ["--tasks", "[0]", "--episodes", "1", "--out", str(out)])
    runpy.run_path(str(RECIPES / "failure_modes.py"))["main"](config)
    table = pd.read_csv(out)
    assert table[["task", "condition", "init_state", "outcome"]].values.tolist() == [[0, "healthy", 30, "success"]]
    assert table["lift_m"].iloc[0] > 0.03


def test_failure_modes_refuses_bad_flags_before_playing():
    with pytest.raises(SystemExit, match="--agent nowhere"):
        parse_config(FailureModesConfig, ["--agent", "nowhere"])
    with pytest.raises(SystemExit, match="--tasks"):
        parse_config(FailureModesConfig, ["--tasks", "[12]"])
    with pytest.raises(SystemExit, match="--oracle_release_radius must be >= 0"):
        parse_config(FailureModesConfig, ["--oracle_release_radius", "-0.02"])
