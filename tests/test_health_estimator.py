"""Tests of the health estimator: its env window, fitting, bad inputs, the key-configured policy and the evaluator's agent."""

import dataclasses
import runpy
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from test_modules import observation, tiny_policy
from torchrl.envs import Compose, InitTracker, TransformedEnv

from hvla.agents import ProprioEpisodes
from hvla.configs import parse_config
from hvla.configs.evaluate import EvaluateConfig
from hvla.configs.train_estimator import TrainEstimatorConfig
from hvla.data.collection import EpisodeSpec
from hvla.envs import DegradedArmEnv, ExecutionNoise, proprio_window
from hvla.evaluation import CheckpointAgent, Condition, grid_episodes
from hvla.evaluation.runner import EpisodeRunner
from hvla.health import health_from_weakness
from hvla.keys import HEALTH_ESTIMATE_KEY, HEALTH_KEY, PROPRIO_FRAME_DIM, PROPRIO_WINDOW_KEY
from hvla.modules import HealthConditionedVLA, HealthEstimator, HealthEstimatorConfig, HealthLatch
from hvla.modules.policy import write_pretrained
from hvla.trainers.estimator import FitConfig, error_by_episode, estimate, fit, held, onset_lags, record_frames

WINDOW = 6
ONSET = 20
#: The shoulder carries the arm: weakened, it sags as soon as it fails.
WEAK_JOINT = 1


@pytest.fixture(scope="module")
def onset_frames() -> TensorDict:
    """Two expert episodes of task 0: one healthy, one with J1 at w=0.8 from step 20 on."""
    starts = [
        EpisodeSpec.make(0, 0, torch.ones(7).numpy()),
        EpisodeSpec.make(0, 1, health_from_weakness(WEAK_JOINT, 0.8), onset_step=ONSET),
    ]
    return record_frames(starts, ProprioEpisodes(WINDOW))


def small_estimator() -> HealthEstimator:
    torch.manual_seed(0)
    return HealthEstimator(HealthEstimatorConfig(window=WINDOW, hidden_dims=(64,)))


def test_the_window_holds_the_executed_actions_and_restarts_with_each_episode():
    noise = ExecutionNoise()
    env = TransformedEnv(
        DegradedArmEnv(num_envs=2, cameras=(), max_episode_steps=3), Compose(proprio_window(3), noise, InitTracker())
    )
    noise.start_episode(0.5, seed=0)
    rollout = env.rollout(5, break_when_any_done=False)
    window = rollout["next", *PROPRIO_WINDOW_KEY]
    assert window.shape == (2, 5, 3, PROPRIO_FRAME_DIM)
    assert env.observation_spec[PROPRIO_WINDOW_KEY].shape == (2, 3, PROPRIO_FRAME_DIM)
    executed = window[:, :, -1, -7:]
    commanded = rollout["action"].clamp(-1, 1)
    assert not torch.allclose(executed[..., :6], commanded[..., :6])  # the noise is in the window, not the command
    assert torch.equal(executed[..., 6], commanded[..., 6])  # the gripper is never perturbed
    assert torch.equal(window[:, 1, -2, -7:], executed[:, 0])  # the window slides
    assert torch.equal(
        window[:, 3, :, -7:], torch.zeros(2, 3, 7).index_copy(1, torch.tensor([2]), executed[:, 3:4])
    )  # reset at 3


def test_a_tiny_fit_lowers_its_loss(onset_frames):
    losses = fit(small_estimator(), onset_frames, FitConfig(steps=80, batch_size=64, lr=3e-3))
    assert sum(losses[-10:]) / 10 < 0.5 * sum(losses[:10]) / 10


def test_the_estimate_moves_after_an_onset(onset_frames):
    estimator = small_estimator()
    fit(estimator, onset_frames, FitConfig(steps=400, batch_size=64, lr=3e-3))
    estimates = estimate(estimator, onset_frames)[:, WEAK_JOINT]
    onset_episode = onset_frames["episode"] == 1
    before = estimates[onset_episode & (onset_frames["step"] <= ONSET)]
    after = estimates[onset_episode & (onset_frames["step"] > ONSET + WINDOW)]
    assert before.mean() > 0.8 and after.mean() < before.mean() - 0.3
    lags = onset_lags(onset_frames, estimate(estimator, onset_frames))
    assert list(lags["joint"]) == [WEAK_JOINT] and lags["lag"].iloc[0] <= 2 * WINDOW


def test_the_error_by_episode_names_the_degraded_joint_of_each_episode(onset_frames):
    estimates = torch.ones(len(onset_frames), 7)  # reads healthy throughout: off by the weakness
    table = error_by_episode(onset_frames, estimates)
    assert list(zip(table["episode"], table["joint"], strict=True)) == [(1, WEAK_JOINT)]  # the healthy episode has none
    row = table.iloc[0]
    assert row["onset"] == ONSET and row["mae"] == pytest.approx(0.8) and row["weakness"] == pytest.approx(0.8)


@pytest.mark.parametrize(
    ("window", "message"),
    [
        (
            torch.zeros(WINDOW, PROPRIO_FRAME_DIM - 1),
            rf"must be \[\.\.\., 6, {PROPRIO_FRAME_DIM}\].*got shape \(6, {PROPRIO_FRAME_DIM - 1}\)",
        ),
        (torch.zeros(WINDOW - 1, PROPRIO_FRAME_DIM), rf"got shape \(5, {PROPRIO_FRAME_DIM}\).*proprio_window\(6\)"),
        (torch.zeros(WINDOW, PROPRIO_FRAME_DIM).index_fill(0, torch.tensor([2]), float("nan")), r"NaN or inf.*steps \[2\]"),
    ],
)
def test_bad_windows_fail_clearly(window, message):
    with pytest.raises(ValueError, match=message):
        small_estimator()(TensorDict({PROPRIO_WINDOW_KEY: window}))


def test_joints_it_does_not_estimate_read_healthy(onset_frames):
    estimator = HealthEstimator(HealthEstimatorConfig(window=WINDOW, hidden_dims=(16,), joints=(WEAK_JOINT,)))
    fit(estimator, onset_frames, FitConfig(steps=5, batch_size=16))
    estimates = estimate(estimator, onset_frames)
    assert torch.equal(estimates[:, [j for j in range(7) if j != WEAK_JOINT]], torch.ones(len(onset_frames), 6))
    assert (estimates[:, WEAK_JOINT] < 1).all()
    with pytest.raises(ValueError, match="joints must be distinct joint ids"):
        HealthEstimatorConfig(joints=(1, 1))


def test_the_estimator_round_trips_and_is_told_apart_from_a_policy(tmp_path):
    estimator = small_estimator()
    estimator.save_pretrained(tmp_path / "estimator")
    window = TensorDict({PROPRIO_WINDOW_KEY: torch.randn(3, WINDOW, PROPRIO_FRAME_DIM)}, batch_size=[3])
    loaded = HealthEstimator.from_pretrained(tmp_path / "estimator")
    assert torch.equal(loaded(window.clone())[HEALTH_ESTIMATE_KEY], estimator.eval()(window.clone())[HEALTH_ESTIMATE_KEY])
    tiny_policy().save_pretrained(tmp_path / "policy")
    with pytest.raises(ValueError, match="not a health estimator checkpoint"):
        HealthEstimator.from_pretrained(tmp_path / "policy")


def test_the_key_configured_policy_reads_the_estimate_not_the_truth():
    truthful = tiny_policy()
    for parameter in truthful.stage("health_projector").parameters():  # zero at first: make it matter
        torch.nn.init.normal_(parameter, std=0.5)
    estimating = HealthConditionedVLA(truthful.config, health_key=HEALTH_ESTIMATE_KEY).eval()
    estimating.load_state_dict(truthful.state_dict())
    assert HEALTH_ESTIMATE_KEY in estimating.in_keys and HEALTH_KEY not in estimating.in_keys
    inputs = observation(2)
    inputs[HEALTH_ESTIMATE_KEY] = inputs[HEALTH_KEY].clone()
    reference = estimating(inputs.clone())["vla_action", "chunk"]
    assert torch.allclose(reference, truthful(inputs.clone())["vla_action", "chunk"])
    other_truth = inputs.clone().set(HEALTH_KEY, torch.ones(2, 7))
    assert torch.equal(estimating(other_truth)["vla_action", "chunk"], reference)
    other_estimate = inputs.clone().set(HEALTH_ESTIMATE_KEY, torch.zeros(2, 7))
    assert not torch.allclose(estimating(other_estimate)["vla_action", "chunk"], reference)


def test_evaluate_adds_an_estimating_agent_keyed_by_the_estimator_weights(tmp_path):
    small_estimator().save_pretrained(tmp_path / "estimator")
    args = [
        "--checkpoint",
        "[base=checkpoints/base, ours=checkpoints/health_residual_dagger]",
        "--device",
        "cpu",
        "--health",
        f"[truth, estimated={tmp_path / 'estimator'}]",
        "--tasks",
        "[0]",
        "--joints",
        "[1]",
        "--episodes",
        "1",
    ]
    agents = parse_config(EvaluateConfig, args).agents()
    assert [agent.name for agent in agents] == ["base", "ours", "ours-estimated"]
    ours, estimating = agents[1], agents[2]
    assert "health_estimator" not in ours.identity() and not ours.env_transforms()
    assert estimating.identity()["health_estimator"]["weights"] == estimating.estimator_weights
    assert estimating.identity()["weights"] == ours.identity()["weights"]
    retrained = small_estimator()
    torch.nn.init.zeros_(retrained.net.mlp[0].weight)
    retrained.save_pretrained(tmp_path / "estimator")
    assert dataclasses.replace(estimating).identity() != estimating.identity()
    with pytest.raises(ValueError, match="health-blind"):
        dataclasses.replace(agents[0], health_estimator=tmp_path / "estimator")


def play_onset_episode(agent: CheckpointAgent) -> TensorDict:
    """Six steps of task 0 with J1 failing to w=0.5 at step 3, played by ``agent``."""
    episode = grid_episodes([Condition.single(WEAK_JOINT, 0.5, onset_step=3)], [0], 1, run_seed=0, first_init_state=30)[0]
    runner = EpisodeRunner(agent, max_episode_steps=6)
    try:
        return runner.rollout(episode)
    finally:
        runner.close()


def latched(latch: HealthLatch, estimates: list[list[float]], starts: set[int] = frozenset({0})) -> torch.Tensor:
    """The latch's J1 output step by step, given each step's J1 estimate per row (the other joints healthy) and
    the steps where episodes start."""
    outputs = []
    for step, value in enumerate(estimates):
        estimate = torch.ones(len(value), 7)
        estimate[:, WEAK_JOINT] = torch.tensor(value)
        inputs = TensorDict({HEALTH_ESTIMATE_KEY: estimate, "is_init": torch.full((len(value), 1), step in starts)}, [len(value)])
        outputs.append(latch(inputs)[HEALTH_ESTIMATE_KEY][:, WEAK_JOINT].clone())
    return torch.stack(outputs)


def test_the_latch_holds_a_lasting_weakness_ignores_a_brief_one_and_forgets_at_a_new_episode():
    # Row 0: a two-step false alarm, then a weakness that lasts three steps and fades from the estimate.
    # Row 1: healthy throughout.
    raw = [[1.0, 1.0], [0.2, 1.0], [0.2, 1.0], [1.0, 1.0], [0.5, 1.0], [0.4, 1.0], [0.5, 1.0], [1.0, 1.0], [1.0, 1.0]]
    out = latched(HealthLatch(confirm_steps=3), raw)
    assert out[:, 1].eq(1.0).all()
    assert out[:6, 0].tolist() == [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]  # the false alarm lasted 2 steps; the weakness not yet 3
    assert out[6:, 0].tolist() == pytest.approx([0.5, 0.5, 0.5])  # seen 3 steps in a row at <= 0.5: held after it fades
    again = latched(HealthLatch(confirm_steps=1), [[0.3], [1.0], [1.0], [1.0]], starts={0, 2})
    assert again[:, 0].tolist() == pytest.approx([0.3, 0.3, 1.0, 1.0])  # a new episode starts healthy


def test_held_replays_the_latch_over_recorded_episodes_in_step_order():
    # Two episodes of 3 and 2 frames: J1 weak for 2 steps in the first; the second starts healthy again.
    frames = TensorDict(episode=torch.tensor([0, 0, 0, 1, 1]), step=torch.tensor([1, 2, 3, 1, 2]), batch_size=[5])
    estimates = torch.ones(5, 7)
    estimates[[1, 2], WEAK_JOINT] = torch.tensor([0.4, 0.3])
    estimates[3, WEAK_JOINT] = 0.9
    out = held(frames, estimates, confirm_steps=2)[:, WEAK_JOINT]
    assert out.tolist() == pytest.approx([1.0, 1.0, 0.4, 1.0, 1.0])
    assert held(frames, estimates, confirm_steps=1)[:, WEAK_JOINT].tolist() == pytest.approx([1.0, 0.4, 0.3, 0.9, 0.9])


def test_the_latch_refuses_bad_settings_and_needs_episode_starts():
    with pytest.raises(ValueError, match="confirm_steps must be >= 1"):
        HealthLatch(confirm_steps=0)
    with pytest.raises(KeyError, match="InitTracker"):
        HealthLatch(confirm_steps=2)(TensorDict({HEALTH_ESTIMATE_KEY: torch.ones(7)}, []))


def test_a_latched_estimating_agent_is_its_own_agent_and_plays(tmp_path):
    tiny_policy().save_pretrained(tmp_path / "policy")
    small_estimator().save_pretrained(tmp_path / "estimator")
    raw = CheckpointAgent(tmp_path / "policy", "tiny-estimated", health_estimator=tmp_path / "estimator")
    holding = dataclasses.replace(raw, name="tiny-held", health_latch=4)
    assert holding.identity()["health_latch"] == 4 and "health_latch" not in raw.identity()
    assert isinstance(holding.build(None)[1], HealthLatch)
    with pytest.raises(ValueError, match="give it a health estimator"):
        CheckpointAgent(tmp_path / "policy", health_latch=4)
    rollout = play_onset_episode(holding)
    assert rollout[HEALTH_ESTIMATE_KEY].diff(dim=0).le(0).all()  # the held estimate never rises within the episode


def test_the_estimating_agent_plays_an_onset_episode_with_an_estimate_every_step(tmp_path):
    tiny_policy().save_pretrained(tmp_path / "policy")
    small_estimator().save_pretrained(tmp_path / "estimator")
    agent = CheckpointAgent(tmp_path / "policy", "tiny-estimated", health_estimator=tmp_path / "estimator")
    rollout = play_onset_episode(agent)
    assert rollout[HEALTH_ESTIMATE_KEY].shape == (6, 7)  # the estimate each step acted on
    assert rollout["next", *HEALTH_KEY][-1, WEAK_JOINT] == 0.5  # the onset struck; the policy saw only the estimate


def test_proprio_episodes_of_a_policy_acting_on_the_estimate_carry_window_and_estimate(tmp_path):
    tiny_policy().save_pretrained(tmp_path / "policy")
    small_estimator().save_pretrained(tmp_path / "estimator")
    start = EpisodeSpec.make(0, 30, health_from_weakness(WEAK_JOINT, 0.5), onset_step=5)
    source = ProprioEpisodes(WINDOW, tmp_path / "policy", health_estimator=tmp_path / "estimator")
    frames = record_frames([start], source)
    rollout = source()(start)
    assert frames["window"].shape[1:] == (WINDOW, PROPRIO_FRAME_DIM) and len(frames) == rollout.shape[0]
    assert HEALTH_ESTIMATE_KEY in rollout.keys(True) and frames["health"][-1, WEAK_JOINT] == 0.5


@pytest.mark.parametrize(
    ("config_class", "args", "message"),
    [
        (TrainEstimatorConfig, ["--episodes", "0"], "--episodes must be >= 1"),
        (TrainEstimatorConfig, ["--policy_share", "2"], "--policy_share must lie in"),
        (TrainEstimatorConfig, ["--execution_noise", "1.5"], "--execution_noise must lie in"),
        (TrainEstimatorConfig, ["--fit.steps", "0"], "--fit.steps must be >= 1"),
        (TrainEstimatorConfig, ["--policy", "nowhere"], "--policy nowhere: no checkpoint there"),
        (TrainEstimatorConfig, ["--estimator.window", "1"], "window must be >= 2"),
        (TrainEstimatorConfig, ["--latch", "0"], "--latch must be >= 1"),
        (TrainEstimatorConfig, ["--policy_estimator", "checkpoints/health_estimator"], "--policy_estimator needs --policy"),
        (
            EvaluateConfig,
            ["--checkpoint", "[checkpoints/health_residual_dagger]", "--health", "[estimated]"],
            "NAME=ESTIMATOR_DIR",
        ),
        (EvaluateConfig, ["--checkpoint", "[checkpoints/base]", "--health", "[]"], "--health names no health source"),
        (EvaluateConfig, ["--checkpoint", "[checkpoints/health_broad_head]", "--health_latch", "5"], "give --health NAME=ESTIMATOR_DIR"),
        (EvaluateConfig, ["--checkpoint", "[checkpoints/health_broad_head]", "--health_latch", "0"], "--health_latch must be >= 1"),
    ],
)
def test_bad_flags_stop_at_parse_time(config_class, args, message):
    with pytest.raises(SystemExit, match=message):
        parse_config(config_class, args)


def test_a_policy_estimator_of_another_window_or_none_at_all_is_refused_before_recording(tmp_path):
    small_estimator().save_pretrained(tmp_path / "estimator")
    policy = ["--policy", "checkpoints/health_broad_head", "--policy_estimator"]
    with pytest.raises(SystemExit, match=f"reads a {WINDOW}-step window and --estimator.window is 16"):
        parse_config(TrainEstimatorConfig, [*policy, str(tmp_path / "estimator")])
    with pytest.raises(SystemExit, match="no config.json"):
        parse_config(TrainEstimatorConfig, [*policy, str(tmp_path / "nowhere")])
    config = parse_config(TrainEstimatorConfig, [*policy, str(tmp_path / "estimator"), "--estimator.window", str(WINDOW)])
    assert config.policy_estimator == tmp_path / "estimator"


def test_the_recipe_writes_the_estimator_and_both_reports(tmp_path):
    flags = ["--episodes", "2", "--validation_episodes", "2", "--fit.steps", "3", "--latch", "2",
             "--estimator.window", str(WINDOW), "--health.healthy_probability", "0", "--health.onset_probability", "1",
             "--output", str(tmp_path)]
    main = runpy.run_path(str(Path(__file__).parents[1] / "recipes" / "train_estimator.py"))["main"]
    main(parse_config(TrainEstimatorConfig, flags))
    assert HealthEstimator.from_pretrained(tmp_path / "model").config.window == WINDOW
    for folder in (tmp_path / "report", tmp_path / "report" / "held"):
        assert {"per_joint_error.csv", "per_episode_error.csv", "onset_lags.csv", "onset_plot.png"} <= {
            path.name for path in folder.iterdir()
        }


def test_an_estimator_of_another_frame_is_refused_by_name(tmp_path):
    estimator = small_estimator()
    narrower = {  # as if saved before the frame gained the commanded torques (7 channels fewer)
        name: tensor[: 2 * (PROPRIO_FRAME_DIM - 7)] if name.startswith("module.normalizer") else tensor
        for name, tensor in estimator.state_dict().items()
    }
    write_pretrained(tmp_path, narrower, estimator.config.to_dict())
    with pytest.raises(ValueError, match=rf"{PROPRIO_FRAME_DIM - 7}-channel frames.*has {PROPRIO_FRAME_DIM}.*train it again"):
        HealthEstimator.from_pretrained(tmp_path)


def test_the_shipped_estimator_loads_verified_and_fills_the_estimate_key():
    estimator = HealthEstimator.from_pretrained(Path(__file__).parents[1] / "checkpoints" / "health_estimator")
    window = torch.zeros(3, estimator.config.window, PROPRIO_FRAME_DIM)
    estimate = estimator(TensorDict({PROPRIO_WINDOW_KEY: window}, [3]))[HEALTH_ESTIMATE_KEY]
    assert estimate.shape == (3, 7) and estimate.ge(0).all() and estimate.le(1).all()
