"""RL refinement: the chunk Gaussian's density, group advantages, shaping, episode starts, and tiny runs
(finite loss, only the projector / queries / RL heads move, checkpoints load back and resume)."""

import json
import math

import mujoco
import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from hvla.envs import DegradedArmEnv, RandomHealth
from hvla.envs.refine import PRIVILEGED_STATE_KEY, EpisodeStarts, RefineEnvFactory
from hvla.envs.scene import PLATE_HEIGHT
from hvla.envs.sim import TARGET_BOWL
from hvla.keys import ACTION_CHUNK_KEY
from hvla.modules import (
    NORMALIZED_CHUNK_KEY,
    ActionHeadConfig,
    CompactBackboneConfig,
    HealthConditionedVLA,
    HealthVLAConfig,
)
from hvla.modules.rl_heads import (
    SAMPLE_LOG_PROB_KEY,
    SAMPLED_CHUNK_KEY,
    ChunkGaussian,
    make_chunk_actor,
    make_exploration_policy,
)
from hvla.objectives.ppo import GROUP_KEY, add_group_key, add_potential_shaping, group_advantage, set_chunk_reward
from hvla.trainers.checkpointing import latest_checkpoint
from hvla.trainers.rl import HEADS_FILE, RefineConfig, refine

IMAGE = 32
TINY = HealthVLAConfig(
    backbone=CompactBackboneConfig(width=32, num_layers=1, num_heads=2, image_size=IMAGE, patch_size=8, num_action_queries=4),
    head=ActionHeadConfig(width=32, num_blocks=1, num_heads=2),
    health_hidden_dim=16,
)
ACTION_STATS = {"q01": [-0.5, -0.4, -0.3, -0.2, -0.1, -0.6, -1.0], "q99": [0.5, 0.2, 0.9, 0.2, 0.3, 0.6, 1.0]}


def _policy(seed: int = 0) -> HealthConditionedVLA:
    torch.manual_seed(seed)
    policy = HealthConditionedVLA(TINY)
    policy.set_normalization_stats({"observation.state": {"q01": [-1.0] * 8, "q99": [1.0] * 8}, "action": ACTION_STATS})
    return policy.eval()


def _weights(directory) -> dict[str, torch.Tensor]:
    manifest = json.loads((directory / "config.json").read_text())
    return load_file(directory / manifest["weights_file"])


def test_chunk_gaussian_density_entropy_and_env_units():
    policy = _policy()
    gaussian = ChunkGaussian(init_std=0.1)
    with torch.no_grad():
        gaussian.log_std.copy_(torch.log(torch.tensor([0.1, 0.2, 0.3, 0.05, 0.1, 0.4, 0.5])))
    actor = make_chunk_actor(policy, gaussian)
    env = DegradedArmEnv(image_size=IMAGE, max_episode_steps=16)
    observation = torch.stack([env.reset(TensorDict(task_id=torch.tensor(t), init_state_id=torch.tensor(0))) for t in (0, 3)])
    env.close()
    with set_exploration_type(ExplorationType.RANDOM):
        sampled = make_exploration_policy(actor, policy)(observation.clone())
    mean = policy(observation.clone())[NORMALIZED_CHUNK_KEY].flatten(-2)
    std = gaussian.log_std.detach().exp().expand(8, 7).flatten()  # per action dim, at every chunk step
    x = sampled[SAMPLED_CHUNK_KEY]
    expected = -0.5 * (((x - mean) / std) ** 2).sum(-1) - std.log().sum() - 28 * math.log(2 * math.pi)
    torch.testing.assert_close(sampled[SAMPLE_LOG_PROB_KEY], expected)
    entropy = actor.get_dist(observation.clone()).entropy()
    torch.testing.assert_close(entropy, (0.5 * math.log(2 * math.pi * math.e) + std.log()).sum().expand(2))
    # The env-unit chunk is the sample, unnormalised with the policy's q01/q99 (gripper passes through).
    q01, q99 = torch.tensor(ACTION_STATS["q01"]), torch.tensor(ACTION_STATS["q99"])
    chunk = x.unflatten(-1, (8, 7))
    env_units = torch.cat([((chunk + 1) / 2 * (q99 - q01 + 1e-8) + q01)[..., :6], chunk[..., 6:]], -1)
    torch.testing.assert_close(sampled[ACTION_CHUNK_KEY], env_units)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(actor(observation.clone())[SAMPLED_CHUNK_KEY], mean)


def _trajectory(task: int, health: list[float], success: bool, length: int) -> TensorDict:
    reward = torch.zeros(length, 1)
    reward[-1] = float(success)
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict(
        task_id=torch.full((length,), task),
        init_state_id=torch.full((length,), 5),
        health=torch.tensor(health).expand(length, 7),
        next=TensorDict(reward=reward, done=done, batch_size=[length]),
        batch_size=[length],
    )


def test_group_advantage_is_centred_per_start():
    weak_elbow, weak_shoulder = [1, 1, 1, 0.5, 1, 1, 1.0], [1, 0.5, 1, 1, 1, 1, 1.0]
    # Same task and init state, different health: two groups, interleaved, of varied lengths.
    episodes = [
        (weak_elbow, True, 3), (weak_shoulder, True, 2), (weak_elbow, False, 4),
        (weak_shoulder, True, 3), (weak_elbow, False, 2), (weak_shoulder, False, 5),
    ]
    batch = torch.cat([_trajectory(2, h, s, n) for h, s, n in episodes])
    out = group_advantage(group_size=3).inv(add_group_key(batch))
    assert out.numel() == batch.numel()
    starts = torch.nonzero(torch.cat([torch.tensor([True]), out["next", "done"][:-1, 0]])).flatten().tolist()
    by_group: dict[tuple, list[tuple[float, float]]] = {}
    for start in starts:
        first = out[start]
        advantage = float(first["advantage"])
        length = int(torch.nonzero(out["next", "done"][start:, 0])[0]) + 1
        assert torch.all(out["advantage"][start : start + length] == advantage), "one advantage per episode"
        ret = float(out["next", "reward"][start : start + length].sum())
        by_group.setdefault(tuple(first[GROUP_KEY].tolist()), []).append((ret, advantage))
    assert len(by_group) == 2 and all(len(group) == 3 for group in by_group.values())
    for group in by_group.values():
        returns = torch.tensor([r for r, _ in group])
        advantages = torch.tensor([a for _, a in group])
        assert abs(float(advantages.mean())) < 1e-6
        torch.testing.assert_close(advantages, (returns - returns.mean()) / returns.std())
    # One success in three outweighs one of two successes in three.
    elbow, shoulder = by_group.values()
    assert max(a for _, a in elbow) > max(a for _, a in shoulder)


def test_a_group_without_contrast_gets_zero_advantage_or_is_dropped():
    batch = torch.cat([_trajectory(0, [1.0] * 7, False, 2) for _ in range(2)])
    assert torch.all(group_advantage(group_size=2).inv(add_group_key(batch.clone()))["advantage"] == 0)
    assert group_advantage(group_size=2, drop_uniform_groups=True).inv(add_group_key(batch)) is None


def test_potential_shaping_rewards_bringing_the_bowl_to_the_plate():
    def privileged(bowl_x: float) -> torch.Tensor:
        return torch.tensor([bowl_x, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])

    batch = TensorDict(
        {
            PRIVILEGED_STATE_KEY: torch.stack([privileged(0.3), privileged(0.1)]),
            "next": {
                PRIVILEGED_STATE_KEY: torch.stack([privileged(0.1), privileged(0.02)]),
                "reward": torch.tensor([[0.0], [1.0]]),
                "terminated": torch.tensor([[False], [True]]),
            },
        },
        batch_size=[2],
    )
    add_potential_shaping(batch, coef=2.0, gamma=0.9)
    # phi = -distance; after success phi(s') = 0.
    torch.testing.assert_close(batch["next", "reward"], torch.tensor([[2.0 * (0.9 * -0.1 + 0.3)], [1.0 + 2.0 * 0.1]]))


def test_a_chunk_whose_episode_succeeds_midway_is_rewarded_and_observed_at_its_end():
    env = RefineEnvFactory(RefineConfig().health, IMAGE, (0,), max_episode_steps=40)()
    observation = env.reset()
    sim = env.base_env.sim
    address, plate = sim.model.joint(TARGET_BOWL).qposadr[0], sim.data.body("plate").xpos
    sim.data.qpos[address : address + 3] = [plate[0], plate[1], plate[2] + PLATE_HEIGHT + 0.03]  # drop it on the plate
    mujoco.mj_forward(sim.model, sim.data)
    observation[ACTION_CHUNK_KEY] = torch.zeros(8, 7)
    chunk = env.step(observation)
    steps = env.base_env.elapsed_steps
    env.close()
    assert chunk["next", "success"].item() and chunk["next", "terminated"].item() and steps < 8
    assert set_chunk_reward(chunk)["next", "reward"].item() == 1.0
    # The privileged state is that of the success step, not of the chunk's start.
    assert chunk["next", *PRIVILEGED_STATE_KEY][-1].item() == pytest.approx(steps / 40)


def test_the_policy_sees_a_fresh_render_after_each_chunk():
    env = RefineEnvFactory(RefineConfig().health, IMAGE, (0,), max_episode_steps=40, chunk_size=4)()
    observation = env.reset()
    observation[ACTION_CHUNK_KEY] = torch.full((4, 7), 0.5)
    chunk = env.step(observation)
    fresh = env.base_env.sim.images()
    env.close()
    assert env.base_env.render_every == 4 and env.base_env.elapsed_steps == 4
    for camera, image in fresh.items():
        assert torch.equal(chunk["next", "observation", "image", camera], torch.from_numpy(image))
        assert not torch.equal(chunk["next", "observation", "image", camera], observation["observation", "image", camera])


def test_episode_starts_repeat_each_start_for_a_group():
    env = TransformedEnv(
        DegradedArmEnv(cameras=(), max_episode_steps=16), EpisodeStarts(RandomHealth(num_degraded=(1, 2), seed=0), repeats=2, seed=0)
    )
    starts = []
    for _ in range(6):
        reset = env.reset()
        starts.append((int(reset["task_id"]), int(reset["init_state_id"]), tuple(reset["health"].tolist())))
    env.close()
    assert starts[0] == starts[1] and starts[2] == starts[3] and starts[4] == starts[5]
    assert len({starts[0], starts[2], starts[4]}) == 3
    assert all(s[1] < 40 and sum(h < 1 for h in s[2]) in (1, 2) for s in starts)


def test_tiny_ppo_run_trains_only_projector_queries_and_heads_and_resumes(tmp_path, capsys):
    policy = _policy()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    config = RefineConfig.tiny(advantage="gae", shaping_coef=1.0)
    result = refine(policy, config, tmp_path)
    assert len(result.history) == 2
    assert all(np.isfinite(record["loss"]) and record["trained_decisions"] > 0 for record in result.history)
    changed = {k for k, v in policy.state_dict().items() if not torch.equal(v, before[k])}
    assert any("health_projector" in k for k in changed) and any("action_queries" in k for k in changed)
    assert all("health_projector" in k or "action_queries" in k for k in changed), sorted(changed)
    checkpoint = latest_checkpoint(tmp_path)
    heads = load_file(checkpoint / HEADS_FILE)
    assert not torch.allclose(heads["gaussian.log_std"], torch.full((7,), math.log(config.init_std)))
    for name, value in policy.state_dict().items():
        torch.testing.assert_close(_weights(checkpoint)[name], value, rtol=0, atol=0, msg=name)
    assert HealthConditionedVLA.from_pretrained(result.model_dir).config == policy.config
    assert (tmp_path / "learning_curve.png").stat().st_size > 1000

    # A fresh policy resumes from the checkpoint: its weights, then the first two iterations kept and a third added.
    fresh = _policy()
    refine(fresh, config, tmp_path)
    assert "resuming" in capsys.readouterr().out
    for name, value in policy.state_dict().items():
        torch.testing.assert_close(fresh.state_dict()[name], value, rtol=0, atol=0, msg=name)
    resumed = refine(fresh, RefineConfig.tiny(advantage="gae", shaping_coef=1.0, iterations=3), tmp_path)
    assert resumed.history[:2] == result.history and resumed.history[-1]["iteration"] == 3
    with pytest.raises(ValueError, match="lr"):
        refine(_policy(), RefineConfig.tiny(advantage="gae", shaping_coef=1.0, iterations=4, lr=1.0), tmp_path)


def test_tiny_group_run_completes_groups_on_sparse_success(tmp_path):
    # A random policy never succeeds: keep its all-failed groups so that the update runs.
    result = refine(_policy(), RefineConfig.tiny(advantage="group", drop_uniform_groups=False), tmp_path)
    assert sum(record["trained_decisions"] for record in result.history) > 0
    assert all(np.isfinite(record["loss"]) for record in result.history)
    with pytest.raises(ValueError, match="gae"):
        RefineConfig.tiny(advantage="group", shaping_coef=1.0)
