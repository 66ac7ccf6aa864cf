"""Collection plans and the resumable collector."""

import json
import runpy
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from hvla.agents.episodes import (
    ExpertEpisodes,
    ExpertLabelledEpisodes,
    PolicyEpisodes,
    PolicyFirstEpisodes,
    play,
)
from hvla.agents.expert import ExpertPolicy
from hvla.configs import parse_config
from hvla.configs.collect import CollectConfig
from hvla.data import EpisodeWriter, RecordingConfig, Source, read_episode_metadata
from hvla.data.collection import (
    EpisodeSpec,
    collect,
    completed_specs,
    ensure_dataset,
    grid_plan,
    healthy_plan,
    paper_plan,
    random_plan,
    with_execution_noise,
)
from hvla.data.commits import LOG_NAME
from hvla.data.features import ACTION_EXECUTED, EXECUTED_ACTION_KEY, SOURCE_KEY
from hvla.envs import DegradedArmEnv, ExecutionNoise, HealthDistribution
from hvla.envs.tasks import TRAIN_INIT_STATES
from hvla.health import health_from_weakness

SHIPPED_BASE = Path(__file__).resolve().parents[1] / "checkpoints" / "base"


def test_plan_sizes_and_contents():
    paper = paper_plan()
    assert len(paper) == 7 * 4 * 2 + 50
    assert sum(spec.metadata(Source.SCRIPTED).degraded_joint == -1 for spec in paper) == 50
    assert len(set(paper)) == len(paper)  # no episode twice
    assert len(grid_plan(3)) == 10 * 7 * 4 * 3
    assert len(healthy_plan(2)) == 20
    multi = random_plan(200, HealthDistribution(num_degraded=(1, 2, 3), weakness=(0.2, 0.9), continuous=True), seed=1)
    counts = {int((np.asarray(spec.health) < 1).sum()) for spec in multi}
    assert counts == {1, 2, 3}
    assert {spec.init_state_id for spec in multi} <= set(TRAIN_INIT_STATES)
    assert random_plan(20, seed=4) == random_plan(20, seed=4)
    onsets = random_plan(200, HealthDistribution(onset_probability=0.5, onset_steps=(10, 20)), seed=2)
    steps = [spec.onset_step for spec in onsets if spec.onset_step is not None]
    assert 60 < len(steps) < 140 and min(steps) >= 10 and max(steps) <= 20
    noisy = with_execution_noise(healthy_plan(2), 0.3)
    assert {spec.execution_noise for spec in noisy} == {0.3} and len(set(healthy_plan(2) + noisy)) == 40
    assert len({spec.seed for spec in healthy_plan(2) + noisy}) == 40  # every episode its own noise
    with pytest.raises(ValueError, match="std"):
        with_execution_noise(healthy_plan(1), 1.5)


def test_an_onset_spec_plays_healthy_until_its_step_then_under_its_health():
    health = health_from_weakness(1, 0.7)
    spec = EpisodeSpec.make(0, 0, health, onset_step=5)
    assert spec.metadata(Source.SCRIPTED).degraded_joint == 1
    assert EpisodeSpec.make(0, 0, np.ones(7)).seed == EpisodeSpec(0, 0, (1.0,) * 7).seed != spec.seed
    rollout = ExpertEpisodes(cameras=())()(spec)
    observed = rollout["observation", "health"].numpy()
    # The failure strikes while step 5 executes: frames 0..5 are healthy, frame 6 on shows it.
    np.testing.assert_array_equal(observed[:6], np.ones((6, 7)))
    np.testing.assert_allclose(observed[6:], np.broadcast_to(health, observed[6:].shape), rtol=1e-6)
    with pytest.raises(ValueError, match="onset_step"):
        EpisodeSpec.make(0, 0, np.ones(7), onset_step=5)


def test_spec_metadata_codes():
    assert EpisodeSpec.make(0, 0, np.ones(7)).metadata(Source.SCRIPTED).degraded_joint == -1
    single = EpisodeSpec.make(1, 60, health_from_weakness(3, 0.7)).metadata(Source.POLICY)
    assert (single.degraded_joint, round(single.weakness, 6), single.init_state_id) == (3, 0.7, 10)
    several = np.ones(7)
    several[[1, 4]] = (0.5, 0.2)
    assert EpisodeSpec.make(0, 0, several).metadata(Source.SCRIPTED).degraded_joint == -2
    with pytest.raises(ValueError, match="J2"):
        EpisodeSpec.make(0, 0, np.r_[1, 1, 2.0, 1, 1, 1, 1])


def test_collection_resumes_without_duplicates(tmp_path):
    plan = [EpisodeSpec.make(2, 0, np.ones(7)), EpisodeSpec.make(8, 1, health_from_weakness(0, 0.3))]
    config = RecordingConfig(root=tmp_path / "data", image_size=(32, 32))
    runner = ExpertEpisodes(image_size=32)
    with EpisodeWriter(config) as writer:
        first = collect(plan[:1], writer, runner, Source.SCRIPTED)
    with EpisodeWriter(config) as writer:
        second = collect(plan, writer, runner, Source.SCRIPTED)
    assert first["saved"] == 1 and second == {"saved": 1, "discarded": 0, "skipped": 1, "successful": 1}
    assert completed_specs(config.root) == set(plan)
    episodes = read_episode_metadata(config.root)
    assert episodes["task_id"].tolist() == [2, 8]
    assert episodes["degraded_joint"].tolist() == [-1, 0]
    assert episodes["success"].all()


def test_a_complete_dataset_of_older_features_is_read_not_reopened(tmp_path):
    root = tmp_path / "data"
    plan = [EpisodeSpec.make(2, 0, np.ones(7))]
    ensure_dataset(root, plan, ExpertEpisodes())
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    del info["features"][ACTION_EXECUTED]  # as recorded before that feature existed
    info_path.write_text(json.dumps(info))

    def never_called():
        raise AssertionError("a complete dataset must not be played again")

    assert ensure_dataset(root, plan, never_called) == root
    with pytest.raises(ValueError, match=r"features \['action_executed'\] differ"):
        ensure_dataset(root, [*plan, EpisodeSpec.make(3, 0, np.ones(7))], ExpertEpisodes())


def test_execution_noise_perturbs_the_executed_action_only():
    noise = ExecutionNoise(correlation=0.8)
    noise.start_episode(0.3, seed=7)
    action = torch.tensor([0.5, -0.2, 0.0, 0.1, 0.0, -0.9, 1.0])
    executed = []
    for _ in range(4000):
        step = TensorDict(action=action.clone())
        executed.append(noise.inv(step)["action"])
        assert torch.equal(step["action"], action)  # the rollout keeps the policy's action
    executed = torch.stack(executed)
    assert (executed[:, 6] == 1.0).all() and executed.abs().max() <= 1.0  # gripper untouched, clipped
    offsets = executed[:, 2] - action[2]  # an unclipped dim: the AR(1) noise itself
    assert abs(offsets.std().item() - 0.3) < 0.03
    lag_one = torch.corrcoef(torch.stack([offsets[:-1], offsets[1:]]))[0, 1].item()
    assert abs(lag_one - 0.8) < 0.05
    noise.start_episode(0.3, seed=7)
    assert torch.equal(noise.inv(TensorDict(action=action.clone()))["action"], executed[0])
    with pytest.raises(ValueError, match="std"):
        noise.start_episode(-0.1, seed=0)


def test_noisy_demonstrations_are_reproducible_and_keep_the_expert_labels(tmp_path):
    clean = EpisodeSpec.make(3, 0, np.ones(7))
    noisy = EpisodeSpec.make(3, 0, np.ones(7), execution_noise=0.3)
    run = ExpertEpisodes(cameras=())()
    clean_rollout, noisy_rollout, again = run(clean), run(noisy), run(noisy)
    assert torch.equal(noisy_rollout["next", "observation", "state"], again["next", "observation", "state"])
    # Same start, same first label; the noisy execution then leaves the clean path.
    assert torch.equal(clean_rollout["action"][0], noisy_rollout["action"][0])
    assert not torch.allclose(clean_rollout["next", "observation", "state"][:10], noisy_rollout["next", "observation", "state"][:10])
    assert bool(noisy_rollout["next", "success"].any())
    # A noisy episode is a spec of its own, and logs written before the field existed still read.
    config = RecordingConfig(root=tmp_path / "data", image_size=(32, 32))
    config.root.mkdir(parents=True)
    (config.root / LOG_NAME).write_text(json.dumps({"spec": {"task_id": 3, "init_state_id": 0, "health": [1.0] * 7}, "episode": 0, "success": True}) + "\n")
    assert completed_specs(config.root) == {clean}
    assert noisy not in completed_specs(config.root)


def test_a_noisy_episode_records_the_experts_actions_and_executes_the_noisy_ones():
    spec = EpisodeSpec.make(3, 0, np.ones(7), execution_noise=0.3)
    noise = ExecutionNoise()
    env = TransformedEnv(DegradedArmEnv(cameras=()), noise)
    executed, base_step = [], env.base_env._step
    env.base_env._step = lambda td: (executed.append(td["action"].clone()), base_step(td))[1]
    noise.start_episode(spec.execution_noise, spec.seed)
    rollout = play(env, ExpertPolicy(env), spec)
    env.close()
    executed = torch.stack(executed)
    recorded = rollout["action"]
    assert len(executed) == len(recorded) and not torch.allclose(executed[:, :6], recorded[:, :6])
    # Replaying the same noise over the recorded actions gives exactly what the simulation ran.
    replay = ExecutionNoise()
    replay.start_episode(spec.execution_noise, spec.seed)
    assert torch.equal(torch.stack([replay.inv(TensorDict(action=a))["action"] for a in recorded]), executed)


def test_policy_first_keeps_the_policys_successes_and_the_experts_rescues(tmp_path):
    solved = EpisodeSpec.make(0, 40, np.ones(7))  # the shipped base solves it
    hovered = EpisodeSpec.make(0, 30, health_from_weakness(1, 0.3))  # its weak shoulder defeats the base, not the expert
    run = PolicyFirstEpisodes(SHIPPED_BASE)()
    kept, rescued = run(solved), run(hovered)
    assert torch.equal(kept["action"], PolicyEpisodes(SHIPPED_BASE)()(solved)["action"])
    assert (kept[SOURCE_KEY] == Source.POLICY).all()
    assert torch.equal(rescued["action"], ExpertEpisodes()()(hovered)["action"])
    assert (rescued[SOURCE_KEY] == Source.SCRIPTED).all() and bool(rescued["next", "success"].any())
    # Recorded under each episode's own source, not the collection's default.
    config = RecordingConfig(root=tmp_path / "data")
    with EpisodeWriter(config) as writer:
        collect([solved, hovered], writer, PolicyFirstEpisodes(SHIPPED_BASE), Source.SCRIPTED)
    assert read_episode_metadata(config.root)["source"].tolist() == ["policy", "scripted"]


def test_expert_labelled_episodes_execute_whole_chunks_and_record_the_experts_labels(tmp_path):
    spec = EpisodeSpec.make(0, 30, health_from_weakness(1, 0.3))  # the base fails it, the expert does not
    expert_only = ExpertLabelledEpisodes(SHIPPED_BASE, expert_share=1.0)()(spec)
    assert torch.equal(expert_only["action"], ExpertEpisodes()()(spec)["action"])
    assert torch.equal(expert_only[EXECUTED_ACTION_KEY], expert_only["action"])

    policy_only = ExpertLabelledEpisodes(SHIPPED_BASE, expert_share=0.0)()(spec)
    assert torch.equal(policy_only[EXECUTED_ACTION_KEY], PolicyEpisodes(SHIPPED_BASE)()(spec)["action"])
    labels = policy_only["action"]
    assert not torch.allclose(labels, policy_only[EXECUTED_ACTION_KEY])
    assert labels.abs().max() <= 1 and set(labels[:, 6].tolist()) <= {-1.0, 1.0}

    mixed = ExpertLabelledEpisodes(SHIPPED_BASE, expert_share=0.5)()
    rollout = mixed(spec)
    assert torch.equal(rollout["action"], mixed(spec)["action"])  # the chunk draws follow the spec's seed
    chunks = (rollout[EXECUTED_ACTION_KEY] == rollout["action"]).all(-1).split(8)
    expert_chunks = [bool(chunk.all()) for chunk in chunks[:-1]]
    assert any(expert_chunks) and not all(expert_chunks)
    assert all(chunk.all() or not chunk.any() for chunk in chunks)  # whole chunks from one of them
    assert (rollout[SOURCE_KEY] == Source.EXPERT_LABELLED).all()
    config = RecordingConfig(root=tmp_path / "data", keep_only_successful=False)
    with EpisodeWriter(config) as writer:
        collect([spec], writer, ExpertLabelledEpisodes(SHIPPED_BASE), Source.SCRIPTED)
    assert read_episode_metadata(config.root)["source"].tolist() == ["expert_labelled"]
    with pytest.raises(ValueError, match="expert_share is a probability"):
        ExpertLabelledEpisodes(SHIPPED_BASE, expert_share=1.5)


def test_policy_first_expert_labelled_episodes_label_only_where_the_policy_fails():
    solved = EpisodeSpec.make(0, 40, np.ones(7))  # the shipped base solves it
    hovered = EpisodeSpec.make(0, 30, health_from_weakness(1, 0.3))  # the base fails it, the expert does not
    run = PolicyFirstEpisodes(SHIPPED_BASE, fallback=ExpertLabelledEpisodes(SHIPPED_BASE, expert_share=0.5))()
    kept, labelled = run(solved), run(hovered)
    assert torch.equal(kept["action"], PolicyEpisodes(SHIPPED_BASE)()(solved)["action"])
    assert (kept[SOURCE_KEY] == Source.POLICY).all() and EXECUTED_ACTION_KEY not in kept.keys()
    assert torch.equal(labelled["action"], ExpertLabelledEpisodes(SHIPPED_BASE, expert_share=0.5)()(hovered)["action"])
    assert (labelled[SOURCE_KEY] == Source.EXPERT_LABELLED).all()


def test_collect_recipe_records_dagger_data_with_expert_labels(tmp_path, monkeypatch):
    monkeypatch.setattr(CollectConfig, "build_plan", lambda self: healthy_plan(1)[:1])
    root = tmp_path / "dagger"
    config = parse_config(CollectConfig, ["--policy", str(SHIPPED_BASE), "--expert_labels", "true", "--plan", "healthy",
                                          "--recording.root", str(root), "--device", "cpu"])
    runpy.run_path(str(SHIPPED_BASE.parents[1] / "recipes" / "collect.py"))["main"](config)
    assert read_episode_metadata(root)["source"].tolist() == ["expert_labelled"]
