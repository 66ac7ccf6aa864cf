"""Residual PPO: zero-init equivalence with the BC policy, the bounded / gated correction, batched episode
starts, a PPO update that raises the return of an easy problem, bad settings rejected early, resume."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from test_rl import IMAGE, _policy
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from hvla.envs import DegradedArmEnv, RandomHealth
from hvla.envs.refine import PRIVILEGED_STATE_DIM, PRIVILEGED_STATE_KEY, EpisodeStarts, PrivilegedState, make_residual_env
from hvla.envs.tasks import TASKS, TRAIN_INIT_STATES
from hvla.keys import (
    ACTION_CHUNK_KEY,
    ACTION_DIM,
    ACTION_KEY,
    HEALTH_KEY,
    INSTRUCTION_KEY,
    JOINT_POS_KEY,
    JOINT_VEL_KEY,
    STATE_DIM,
    STATE_KEY,
)
from hvla.modules import ChunkedPolicy
from hvla.modules.residual import (
    BASE_ACTION_KEY,
    CHUNK_STEP_KEY,
    CRITIC_INPUT_KEYS,
    RESIDUAL_INPUT_KEYS,
    RESIDUAL_LOC_KEY,
    RESIDUAL_LOG_PROB_KEY,
    RESIDUAL_SAMPLE_KEY,
    RESIDUAL_VALUE_KEY,
    ApplyResidual,
    ResidualActor,
    ResidualCritic,
    ResidualSpec,
    TaskInstruction,
    load_residual,
    make_residual_actor,
    make_residual_policy,
    residual_chunk_policy,
    save_residual,
)
from hvla.trainers.checkpointing import latest_checkpoint
from hvla.trainers.residual import ACTOR_FILE, ResidualPPOConfig, _update, make_residual_collector, train_residual


def _perturbed(actor: ResidualActor) -> ResidualActor:
    with torch.no_grad():
        for parameter in actor.parameters():
            parameter.add_(torch.randn_like(parameter))
    return actor


@pytest.mark.parametrize("tanh", [False, True], ids=["ppo_actor", "sac_actor"])
def test_zero_initialised_residual_acts_exactly_as_the_chunk_policy(tanh):
    policy = _policy()
    actions = {}
    for name in ("bc", "residual"):
        env = TransformedEnv(
            DegradedArmEnv(num_envs=2, image_size=IMAGE, max_episode_steps=12, render_every=8, seed=0), InitTracker()
        )
        env.set_seed(0)
        chunks = ChunkedPolicy(policy, action_key=BASE_ACTION_KEY if name == "residual" else ACTION_KEY, step_key=CHUNK_STEP_KEY)
        acting = (
            make_residual_policy(chunks, ResidualActor(ResidualSpec(hidden_dim=16, tanh=tanh)), explore=False)
            if name == "residual"
            else chunks
        )
        actions[name] = env.rollout(10, acting, break_when_any_done=False)
    assert torch.equal(actions["bc"][ACTION_KEY], actions["residual"][ACTION_KEY])
    assert torch.equal(actions["residual"][CHUNK_STEP_KEY][0], torch.tensor([0, 1, 2, 3, 4, 5, 6, 7, 0, 1]))


def test_correction_is_bounded_by_the_scale_and_gated_off_for_a_healthy_arm():
    base = torch.zeros(3, ACTION_DIM)
    sample = torch.tensor([[5.0] * ACTION_DIM, [-0.5] * ACTION_DIM, [5.0] * ACTION_DIM])
    health = torch.ones(3, 7)
    health[:2, 3] = 0.4
    assert torch.allclose(ApplyResidual(ResidualSpec(scale=0.2))(base, sample, health)[:2, 0], torch.tensor([0.2, -0.1]))
    gated = ApplyResidual(ResidualSpec(scale=0.2, gate_healthy=True))(base, sample, health)
    assert torch.equal(gated[2], base[2]) and gated[0, 0] == pytest.approx(0.2)
    assert ApplyResidual(ResidualSpec(scale=0.5))(torch.full((1, ACTION_DIM), 0.9), sample[:1], health[:1]).max() == 1.0


def test_saved_residual_loads_back_identically(tmp_path):
    actor = _perturbed(ResidualActor(ResidualSpec(hidden_dim=8, scale=0.1, gate_healthy=True)))
    loaded = load_residual(save_residual(actor, tmp_path / "residual"))
    assert loaded.spec == actor.spec
    for (name, value), (_, other) in zip(actor.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(value, other), name


def test_batched_episode_starts_and_privileged_state_per_row():
    env = DegradedArmEnv(num_envs=3, cameras=(), max_episode_steps=5)
    starts = EpisodeStarts(RandomHealth(num_degraded=1, seed=0), seed=1)
    env = TransformedEnv(env, starts)
    env.append_transform(PrivilegedState())
    reset = env.reset()
    assert reset[PRIVILEGED_STATE_KEY].shape == (3, PRIVILEGED_STATE_DIM)
    assert torch.equal(reset["init_state_id"], torch.from_numpy(starts._episodes[:, 1]))
    assert set(reset["init_state_id"].tolist()) <= set(TRAIN_INIT_STATES)
    assert ((reset[HEALTH_KEY] < 1).sum(-1) == 1).all()
    kept = reset["init_state_id"].clone()
    partial = reset.clone().set("_reset", torch.tensor([[True], [False], [False]]))
    again = env.reset(partial)
    assert torch.equal(again["init_state_id"][1:], kept[1:])
    assert again[PRIVILEGED_STATE_KEY][0, -1] == 0


def residual_observation(rows: int) -> dict:
    """What the residual actor and critic read, for ``rows`` arms at rest with every joint at w = 0.5."""
    return {
        STATE_KEY: torch.zeros(rows, STATE_DIM),
        JOINT_POS_KEY: torch.zeros(rows, 7),
        JOINT_VEL_KEY: torch.zeros(rows, 7),
        HEALTH_KEY: torch.full((rows, 7), 0.5),
        PRIVILEGED_STATE_KEY: torch.zeros(rows, PRIVILEGED_STATE_DIM),
        "task_id": torch.zeros(rows, dtype=torch.long),
    }


def _bandit_batch(actor: ResidualActor, rows: int, target: torch.Tensor, explore: bool = True) -> TensorDict:
    """One-step episodes whose reward is -|executed action - target|^2: the residual must learn a constant shift."""
    observation = residual_observation(rows)
    batch = TensorDict(
        {**observation, BASE_ACTION_KEY: torch.zeros(rows, ACTION_DIM), CHUNK_STEP_KEY: torch.zeros(rows, dtype=torch.long)},
        batch_size=[rows],
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC):
        make_residual_actor(actor)(batch)
    action = ApplyResidual(actor.spec)(batch[BASE_ACTION_KEY], batch[RESIDUAL_SAMPLE_KEY], batch[HEALTH_KEY])
    flags = torch.ones(rows, 1, dtype=torch.bool)
    batch["next"] = TensorDict(
        {**observation, "reward": -(action - target).pow(2).sum(-1, keepdim=True), "done": flags, "terminated": flags},
        batch_size=[rows],
    )
    return batch.unsqueeze(-1)  # [rows, time 1]


def test_a_ppo_update_raises_the_return_of_an_easy_problem():
    from torchrl.modules import ValueOperator
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    torch.manual_seed(0)
    config = ResidualPPOConfig.tiny(ppo_epochs=4, minibatch_size=64, lr=3e-3)
    actor = ResidualActor(ResidualSpec(hidden_dim=32, scale=0.5, init_std=0.5))
    value = ValueOperator(ResidualCritic(32), in_keys=CRITIC_INPUT_KEYS, out_keys=[RESIDUAL_VALUE_KEY])
    loss = ClipPPOLoss(make_residual_actor(actor), value, entropy_bonus=False, normalize_advantage=True, functional=False)
    loss.set_keys(action=RESIDUAL_SAMPLE_KEY, sample_log_prob=RESIDUAL_LOG_PROB_KEY, value=RESIDUAL_VALUE_KEY)
    optimizer = torch.optim.Adam(
        [{"params": list(actor.parameters()), "lr": 3e-3}, {"params": list(value.parameters()), "lr": 3e-3}]
    )
    target = torch.tensor([0.3, -0.3, 0.2, 0.0, 0.0, 0.0, -0.2])
    first = float(_bandit_batch(actor, 1, target, explore=False)["next", "reward"].mean())
    for _ in range(15):
        stats = _update(
            _bandit_batch(actor, 256, target), GAE(gamma=1.0, lmbda=1.0, value_network=value), loss, optimizer, config
        )
        assert math.isfinite(stats["loss"])
    last = float(_bandit_batch(actor, 1, target, explore=False)["next", "reward"].mean())
    assert last > first + 0.5 * abs(first), (first, last)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"num_envs": 0}, "num_envs"),
        ({"lr": 0.0}, "lr"),
        ({"scale": 0.0}, "scale"),
        ({"weakness": (0.9, 0.2)}, "weakness"),
        ({"gamma": 1.5}, "gamma"),
        ({"collector_workers": 0}, "collector_workers"),
        ({"collector_backend": "mpi"}, "--residual.collector_backend"),
    ],
)
def test_bad_residual_settings_are_rejected_at_construction(overrides, message):
    with pytest.raises(ValueError, match=message):
        ResidualPPOConfig(**overrides)


def test_bad_algorithm_is_rejected_before_loading_anything():
    from hvla.configs.rl_refine import RLRefineConfig

    with pytest.raises(ValueError, match="--algorithm"):
        RLRefineConfig(algorithm="sac")


def test_tiny_run_checkpoints_and_resumes(tmp_path):
    config = ResidualPPOConfig.tiny(max_episode_steps=12)
    first = train_residual(_policy(), config, tmp_path)
    assert first.iterations == 2 and len(first.history) == 2
    assert all(math.isfinite(r["loss"]) for r in first.history)
    assert first.history[1]["episodes"] >= 2  # 2 arms x 32 steps, 12-step episodes
    assert (tmp_path / "success_curve.png").is_file()
    saved = latest_checkpoint(tmp_path) / ACTOR_FILE
    assert saved.is_file()
    resumed = train_residual(_policy(), ResidualPPOConfig.tiny(max_episode_steps=12, iterations=3), tmp_path)
    assert resumed.iterations == 3 and resumed.history[:2] == first.history
    assert resumed.history[2]["total_env_steps"] == 3 * 2 * 16
    with pytest.raises(ValueError, match="other settings"):
        train_residual(_policy(), ResidualPPOConfig.tiny(max_episode_steps=12, iterations=4, scale=0.1), tmp_path)


def test_residual_env_renders_only_at_chunk_starts():
    env = make_residual_env(2, RandomHealth(num_degraded=1).distribution, IMAGE, (0,), max_episode_steps=30, chunk_size=4)
    assert env.base_env.render_every == 4 and env.batch_size == (2,)
    rollout = env.rollout(6, break_when_any_done=False)
    frames = rollout["next", "observation", "image", "agentview"][0]
    assert torch.equal(frames[0], frames[2]) and not np.array_equal(frames[2].numpy(), frames[3].numpy())


def test_residual_env_carries_no_instruction_and_its_chunk_policy_reads_it_from_the_task():
    env = make_residual_env(3, RandomHealth(num_degraded=1).distribution, IMAGE, (0,), max_episode_steps=30)
    reset = env.reset()
    assert INSTRUCTION_KEY not in reset.keys() and INSTRUCTION_KEY not in env.observation_spec.keys()
    seen = []

    def plan(task_id, texts):
        seen.append((task_id.tolist(), texts))
        return torch.zeros(*task_id.shape, 8, ACTION_DIM)

    chunks = residual_chunk_policy(TensorDictModule(plan, in_keys=["task_id", INSTRUCTION_KEY], out_keys=[ACTION_CHUNK_KEY]))
    out = chunks(reset)
    assert INSTRUCTION_KEY not in out.keys() and out[BASE_ACTION_KEY].shape == (3, ACTION_DIM)
    tasks, texts = seen[0]
    assert ([texts] * 3 if isinstance(texts, str) else list(texts)) == [TASKS[task].instruction for task in tasks]
    with pytest.raises(ValueError, match=r"task_id \[10\] has no instruction"):
        TaskInstruction()(TensorDict(task_id=torch.tensor([1, 10]), batch_size=[2]))


def test_partial_reset_of_a_batched_env_keeps_running():
    env = TransformedEnv(DegradedArmEnv(num_envs=2, cameras=(), max_episode_steps=5), InitTracker())
    reset = env.reset()
    env.base_env._elapsed[0] = 2  # row 0's episode ends three steps before row 1's
    rollout = env.rollout(8, auto_reset=False, tensordict=reset, break_when_any_done=False)
    assert rollout["next", "done"].squeeze(-1).sum(-1).tolist() == [2, 1]


def test_two_collector_processes_act_with_the_residual_synced_after_an_update():
    config = ResidualPPOConfig.tiny(max_episode_steps=12, collector_workers=2)
    actor = ResidualActor(config.spec)
    collector = make_residual_collector(config, _policy(), actor, iteration=0)
    try:
        batches = iter(collector)
        first = next(batches)
        assert first.batch_size == (2, 2, 16)  # workers, arms, steps: time stays last
        assert first[RESIDUAL_LOC_KEY].abs().max() == 0  # the zero-initialised residual
        assert not torch.equal(first["init_state_id"][0], first["init_state_id"][1])  # each worker draws its own starts
        _perturbed(actor)
        collector.update_policy_weights_()
        second = next(batches)
        with torch.no_grad():
            expected, _ = actor(*[second[key] for key in RESIDUAL_INPUT_KEYS])
        assert expected.abs().max() > 0 and torch.allclose(second[RESIDUAL_LOC_KEY], expected, atol=1e-5)
    finally:
        collector.shutdown()
