"""Residual SAC (RLPD): the completed transition stream, the expert's prior transitions, SAC updates that raise the
return of an easy problem, bad settings rejected early, checkpoints with both replay buffers, resume."""

import math

import pytest
import torch
from tensordict import TensorDict
from test_residual import residual_observation
from test_rl import _policy
from torchrl.envs.utils import ExplorationType, set_exploration_type

from hvla.configs.rl_refine import RLRefineConfig
from hvla.keys import ACTION_DIM, ACTION_KEY, HEALTH_KEY
from hvla.modules.residual import (
    BASE_ACTION_KEY,
    CHUNK_STEP_KEY,
    RESIDUAL_INPUT_KEYS,
    RESIDUAL_SAMPLE_KEY,
    ApplyResidual,
    DeterministicResidual,
    ResidualActor,
    load_residual,
    make_residual_actor,
)
from hvla.trainers.checkpointing import TRAINER_STATE, latest_checkpoint
from hvla.trainers.residual_sac import ResidualSAC, ResidualSACConfig, train_residual_sac
from hvla.trainers.residual_transitions import TRANSITION_KEYS, ResidualTransitions, record_prior_transitions


def _stream_batch(first_step: int, rows: int = 2, steps: int = 3) -> TensorDict:
    """A [rows, steps] collector-like batch whose base action and step index count the steps from ``first_step``."""
    count = torch.arange(first_step, first_step + steps).expand(rows, steps)
    plan = {BASE_ACTION_KEY: count.unsqueeze(-1).float().expand(rows, steps, ACTION_DIM), CHUNK_STEP_KEY: count % 8}
    observation = {key: value.unsqueeze(1).expand(rows, steps, *value.shape[1:]) for key, value in residual_observation(rows).items()}
    done = (count == 4).unsqueeze(-1)
    flags = {"reward": done.float(), "done": done, "terminated": torch.zeros_like(done), "success": done}
    return TensorDict(
        {**observation, **plan, RESIDUAL_SAMPLE_KEY: torch.zeros(rows, steps, ACTION_DIM), "next": {**observation, **flags}},
        batch_size=[rows, steps],
    )


def test_transitions_take_the_next_plan_from_the_following_step_across_batches():
    stream = ResidualTransitions()
    first, second = stream(_stream_batch(0)), stream(_stream_batch(3))
    assert first.numel() == 4 and second.numel() == 6  # each row's last step waits for the next batch
    transitions = torch.cat([first.reshape(2, 2), second.reshape(2, 3)], dim=1)
    assert torch.equal(transitions[CHUNK_STEP_KEY][0], torch.arange(5))
    assert torch.equal(transitions["next", *CHUNK_STEP_KEY][0], torch.arange(1, 6))
    assert torch.equal(transitions["next", *BASE_ACTION_KEY][0, :, 0], torch.arange(1, 6).float())
    assert torch.equal(transitions["next", "terminated"], transitions["next", "done"])  # episode ends are terminal
    assert transitions["next", "terminated"][0, :, 0].tolist() == [False, False, False, False, True]
    assert set(transitions.keys(True, True)) >= set(TRANSITION_KEYS)


def test_expert_prior_transitions_are_residual_actions_the_env_executed():
    config = ResidualSACConfig.tiny(max_episode_steps=12)
    prior, stats = record_prior_transitions(_policy(), config, 40)
    assert prior.numel() == 40 and stats["episodes"] >= 2
    sample = prior[RESIDUAL_SAMPLE_KEY]
    assert sample.abs().max() <= 1 and sample.abs().sum() > 0
    steps = prior[CHUNK_STEP_KEY].reshape(-1)
    following = prior["next", *CHUNK_STEP_KEY].reshape(-1)
    ongoing = ~prior["next", "done"].reshape(-1)
    assert torch.equal(following[ongoing], (steps[ongoing] + 1) % 8)


def _bandit(actor: ResidualActor, rows: int, target: torch.Tensor, sample: torch.Tensor | None = None) -> TensorDict:
    """One-step episodes with reward -|executed action - target|^2; u drawn from ``actor`` unless given."""
    observation = residual_observation(rows)
    batch = TensorDict(
        {**observation, BASE_ACTION_KEY: torch.zeros(rows, ACTION_DIM), CHUNK_STEP_KEY: torch.zeros(rows, dtype=torch.long)},
        batch_size=[rows],
    )
    if sample is None:
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            make_residual_actor(actor)(batch)
    else:
        batch.set(RESIDUAL_SAMPLE_KEY, sample.expand(rows, ACTION_DIM))
    action = ApplyResidual(actor.spec)(batch[BASE_ACTION_KEY], batch[RESIDUAL_SAMPLE_KEY], batch[HEALTH_KEY])
    flags = torch.ones(rows, 1, dtype=torch.bool)
    batch["next"] = TensorDict(
        {
            **observation,
            BASE_ACTION_KEY: torch.zeros(rows, ACTION_DIM),
            CHUNK_STEP_KEY: torch.ones(rows, dtype=torch.long),
            "reward": -(action - target).pow(2).sum(-1, keepdim=True),
            "done": flags,
            "terminated": flags,
        },
        batch_size=[rows],
    )
    return batch.select(*TRANSITION_KEYS)


def _deterministic_return(actor: ResidualActor, target: torch.Tensor) -> float:
    batch = _bandit(actor, 1, target, sample=torch.zeros(ACTION_DIM))
    with torch.no_grad():
        sample = DeterministicResidual(actor)(*[batch[key] for key in RESIDUAL_INPUT_KEYS])
    action = ApplyResidual(actor.spec)(batch[BASE_ACTION_KEY], sample, batch[HEALTH_KEY])
    return float(-(action - target).pow(2).sum())


def test_sac_updates_with_expert_prior_data_raise_the_return_of_an_easy_problem():
    torch.manual_seed(0)
    config = ResidualSACConfig.tiny(
        batch_size=128, prior_transitions=512, buffer_size=2048, critic_lr=3e-3, lr=3e-3, scale=0.5, alpha_init=0.01
    )
    actor = ResidualActor(config.spec)
    sac = ResidualSAC(actor, config)
    target = torch.tensor([0.3, -0.3, 0.2, 0.0, 0.0, 0.0, -0.2])
    sac.prior.extend(_bandit(actor, 512, target, sample=target / config.scale))  # the expert: the best action
    first = _deterministic_return(actor, target)
    for _ in range(10):
        sac.online.extend(_bandit(actor, 128, target))
        for _ in range(30):
            stats = sac.update(sac.sample())
        assert math.isfinite(stats["loss_qvalue"]) and math.isfinite(stats["loss_actor"])
    last = _deterministic_return(actor, target)
    assert last > first + 0.5 * abs(first), (first, last)


def test_critic_warmup_trains_the_critics_alone_then_the_penalised_actor_moves():
    torch.manual_seed(0)
    config = ResidualSACConfig.tiny(critic_warmup_updates=3, residual_penalty=1.0)
    actor = ResidualActor(config.spec)
    sac = ResidualSAC(actor, config)
    target = torch.full((ACTION_DIM,), 0.2)
    sac.prior.extend(_bandit(actor, 32, target, sample=target / config.scale))
    sac.online.extend(_bandit(actor, 64, target))
    start = {name: value.clone() for name, value in actor.state_dict().items()}
    critics = sac.loss.qvalue_network_params.clone()
    for _ in range(3):
        sac.update(sac.sample())
    assert all(torch.equal(start[name], value) for name, value in actor.state_dict().items())
    assert not all(
        torch.equal(a, b) for a, b in zip(critics.values(True, True), sac.loss.qvalue_network_params.values(True, True))
    )
    sac.update(sac.sample())
    assert not all(torch.equal(start[name], value) for name, value in actor.state_dict().items())
    assert sac.state_dict()["updates_done"] == 4


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"num_envs": 0}, "--sac.num_envs"),
        ({"prior_fraction": 1.0}, "--sac.prior_fraction"),
        ({"prior_transitions": 0}, "--sac.prior_transitions"),
        ({"batch_size": 1}, "--sac.batch_size"),
        ({"utd_ratio": 0.0}, "--sac.utd_ratio"),
        ({"buffer_size": 100}, "--sac.buffer_size"),
        ({"scale": 0.0}, "scale"),
        ({"collector_workers": 2}, "--sac.collector_workers"),
        ({"residual_penalty": -1.0}, "--sac.critic_warmup_updates and --sac.residual_penalty"),
    ],
)
def test_bad_sac_settings_are_rejected_at_construction(overrides, message):
    with pytest.raises(ValueError, match=message):
        ResidualSACConfig(**overrides)


def test_the_recipe_accepts_residual_sac():
    assert RLRefineConfig(algorithm="residual_sac").sac.spec.tanh


def test_tiny_sac_run_checkpoints_both_buffers_and_resumes(tmp_path):
    config = ResidualSACConfig.tiny(max_episode_steps=12)
    first = train_residual_sac(_policy(), config, tmp_path)
    assert first.iterations == 2 and all(r["updates"] > 0 for r in first.history)
    assert all(math.isfinite(r["loss_qvalue"]) for r in first.history)
    assert load_residual(first.residual_dir).spec.tanh
    state = torch.load(latest_checkpoint(tmp_path) / TRAINER_STATE, weights_only=False)
    assert state["prior_stats"]["episodes"] >= 2
    resumed = train_residual_sac(_policy(), ResidualSACConfig.tiny(max_episode_steps=12, iterations=3), tmp_path)
    assert resumed.iterations == 3 and resumed.history[:2] == first.history
    state = torch.load(latest_checkpoint(tmp_path) / TRAINER_STATE, weights_only=False)
    # 2 x 15 + 2 x 16 transitions before the checkpoint, then the resumed run's 2 x 15 (each row's last step held back).
    assert state["online_buffer"]["_storage"]["_len"] == 30 + 32 + 30
    assert state["prior_buffer"]["_storage"]["_len"] == 32
    with pytest.raises(ValueError, match="other settings"):
        train_residual_sac(_policy(), ResidualSACConfig.tiny(max_episode_steps=12, iterations=4, utd_ratio=2.0), tmp_path)


def test_exploring_sac_residual_stays_within_its_bound():
    actor = ResidualActor(ResidualSACConfig.tiny(init_std=3.0).spec)
    batch = _bandit(actor, 256, torch.zeros(ACTION_DIM))
    assert batch[RESIDUAL_SAMPLE_KEY].abs().max() < 1 and batch[RESIDUAL_SAMPLE_KEY].std() > 0.5
    assert ACTION_KEY not in batch.keys()
