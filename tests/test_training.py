"""Chunk BC training: the loss falls, only the intended parameters move, resume is exact, bad input fails."""

import json
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from safetensors.torch import load_file
from torch.utils.data import ConcatDataset

from hvla.agents.episodes import ExpertEpisodes
from hvla.data import (
    EpisodeWriter,
    RecordingConfig,
    Source,
    batch_to_tensordict,
    hold_out_episodes,
    load_quantile_stats,
    make_dataloader,
    open_training_dataset,
)
from hvla.data.collection import collect, healthy_plan
from hvla.keys import ACTION_IS_PAD_KEY, HEALTH_KEY
from hvla.modules import (
    NORMALIZED_CHUNK_KEY,
    ActionHeadConfig,
    CompactBackboneConfig,
    HealthConditionedVLA,
    HealthVLAConfig,
)
from hvla.objectives import add_bc_targets, chunk_bc_loss, chunk_l1_by_condition, out_of_range_targets
from hvla.trainers import TRAINER_STATE, MethodConfig, StepBatchSampler, TrainConfig, fine_tune, train
from hvla.trainers.averaging import ParameterEMA
from hvla.trainers.checkpointing import CHECKSUMS

IMAGE = 32
TINY = HealthVLAConfig(
    use_health=False,
    backbone=CompactBackboneConfig(width=32, num_layers=1, num_heads=2, image_size=IMAGE, patch_size=8, num_action_queries=4),
    head=ActionHeadConfig(width=32, num_blocks=1, num_heads=2),
    health_hidden_dim=16,
)


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "expert"
    with EpisodeWriter(RecordingConfig(root=root, image_size=(IMAGE, IMAGE))) as writer:
        plan = healthy_plan(1)[:2]  # two tasks, one healthy episode each
        collect(plan, writer, ExpertEpisodes(image_size=IMAGE), Source.SCRIPTED)
    return root


def _base(dataset_root: Path, seed: int = 0) -> HealthConditionedVLA:
    torch.manual_seed(seed)
    policy = HealthConditionedVLA(TINY)
    policy.set_normalization_stats(load_quantile_stats(dataset_root))
    return policy


def _weights(directory: Path) -> dict[str, torch.Tensor]:
    manifest = json.loads((directory / "config.json").read_text())
    return load_file(directory / manifest["weights_file"])


CONFIG = dict(batch_size=8, lr=3e-3, warmup_steps=2, num_workers=0, log_every=2, checkpoint_every=4)


def test_l1_chunk_loss_masks_padded_steps(dataset_root):
    policy = _base(dataset_root).eval()
    loss = chunk_bc_loss(policy)
    dataset = open_training_dataset(dataset_root)
    batch = add_bc_targets(batch_to_tensordict(torch.utils.data.default_collate([dataset[i] for i in (0, len(dataset) - 1)])), policy)
    assert batch[ACTION_IS_PAD_KEY][1].sum() == 7  # the last frame's chunk is all padding but its first step
    prediction = policy(batch.clone())[NORMALIZED_CHUNK_KEY]
    expected = (prediction - batch[NORMALIZED_CHUNK_KEY]).abs()[~batch[ACTION_IS_PAD_KEY]].mean()
    torch.testing.assert_close(loss(batch)["loss_bc"], expected)


def test_gripper_convention_round_trips(dataset_root):
    policy = _base(dataset_root)
    action = torch.tensor([[0.3, -0.2, 0.9, 0.0, 0.1, -0.4, -1.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    normalized = policy.normalize_action(action)
    assert normalized[:, 6].tolist() == [-1.0, 1.0]  # -1 open / +1 close, unnormalised end to end
    restored = policy.stage("unnormalize_action")(normalized)
    torch.testing.assert_close(restored[:, 6], action[:, 6])


def test_unclipped_targets_keep_actions_beyond_the_statistics(dataset_root):
    policy = _base(dataset_root)
    action = torch.tensor([[0.0, 0.0, 0.0, 5.0, -5.0, 0.0, 1.0]])  # rotations far beyond any demonstration
    clipped, unclipped = policy.normalize_action(action), policy.normalize_action(action, clip=False)
    assert clipped[0, 3:5].tolist() == [1.0, -1.0] and unclipped[0, 3] > 1 and unclipped[0, 4] < -1
    torch.testing.assert_close(policy.stage("unnormalize_action")(unclipped), action)
    dataset = open_training_dataset(dataset_root)
    own = out_of_range_targets(policy, dataset)
    assert own.index.tolist() == [-1] and 0 < own[-1] < 0.2  # q01/q99: a few percent outside per dim
    rotations_elsewhere = ([-1, -1, -1, 10, 10, 10, -1], [1, 1, 1, 11, 11, 11, 1])  # no demonstrated rotation in range
    policy.stage("unnormalize_action").set_statistics(*rotations_elsewhere, "action")
    assert out_of_range_targets(policy, dataset)[-1] == 1.0


def _dataset_loss(policy: HealthConditionedVLA, dataset) -> float:
    """The eval-mode L1 chunk loss of ``policy`` on every fourth frame of ``dataset`` (one fixed batch)."""
    frames = [dataset[i] for i in range(0, len(dataset), 4)]
    batch = add_bc_targets(batch_to_tensordict(torch.utils.data.default_collate(frames)), policy)
    with torch.no_grad():
        return chunk_bc_loss(policy.eval())(batch)["loss_bc"].item()


def test_training_lowers_the_loss(dataset_root, tmp_path):
    policy = _base(dataset_root)
    dataset = open_training_dataset(dataset_root)
    before = _dataset_loss(policy, dataset)
    result = train(policy, dataset, TrainConfig(steps=30, **CONFIG), tmp_path)
    history = torch.load(tmp_path / "checkpoints" / (tmp_path / "latest").read_text() / "trainer_state.pt", weights_only=False)["history"]
    assert len(history) == 30 and all(math.isfinite(loss) for _, loss in history)
    after = _dataset_loss(policy, dataset)
    assert after < 0.8 * before
    assert (tmp_path / "loss_curve.png").stat().st_size > 1000
    assert HealthConditionedVLA.from_pretrained(result.model_dir).config == policy.config


def test_per_condition_loss_falls_where_a_model_was_trained(dataset_root, tmp_path):
    dataset = open_training_dataset(dataset_root)
    policy = _base(dataset_root)
    before = chunk_l1_by_condition(policy, dataset, frames_per_condition=64)
    train(policy, dataset, TrainConfig(steps=20, **CONFIG), tmp_path)
    after = chunk_l1_by_condition(policy, dataset, frames_per_condition=64)
    assert list(before.index) == [(-1, 0.0)]  # the fixture's episodes are healthy
    assert list(before.columns) == ["position", "rotation", "gripper"]
    assert (after < before).all(axis=None), (before, after)
    frames = dataset.hf_dataset.remove_columns(["meta.weakness"])  # a dataset recorded without our metadata
    with pytest.raises(ValueError, match="lacks \\['meta.weakness'\\]"):
        chunk_l1_by_condition(policy, SimpleNamespace(hf_dataset=frames, root=dataset_root))


def test_training_reads_datasets_aggregated_with_concat_dataset(dataset_root, tmp_path):
    # bc_finetune's DAgger rounds train on the expert data plus every round's labelled rollouts.
    dataset = open_training_dataset(dataset_root)
    aggregate = ConcatDataset([dataset, dataset])
    result = train(_base(dataset_root), aggregate, TrainConfig(steps=4, **CONFIG), tmp_path)
    assert result.steps == 4 and math.isfinite(result.final_loss)


@pytest.mark.parametrize("residual", [False, True])
def test_from_base_is_in_eval_mode_with_only_the_new_parts_trainable(dataset_root, tmp_path, residual):
    _base(dataset_root).save_pretrained(tmp_path / "base")
    policy = HealthConditionedVLA.from_base(tmp_path / "base", health_residual=residual)
    assert not any(module.training for module in policy.modules())
    new_parts = ("health_projector", "health_residual") if residual else ("health_projector",)
    trainable = {name for name, p in policy.named_parameters() if p.requires_grad}
    assert trainable == {name for name, _ in policy.named_parameters() if name.split(".")[1] in new_parts}


def test_finetuning_changes_only_the_projector_and_queries(dataset_root, tmp_path):
    base_dir = tmp_path / "base"
    _base(dataset_root).save_pretrained(base_dir)
    policy = HealthConditionedVLA.from_base(base_dir)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    train(policy, open_training_dataset(dataset_root), TrainConfig(steps=6, **CONFIG), tmp_path / "run", trainable=["health_projector", "action_queries"])
    changed = {k for k, v in policy.state_dict().items() if not torch.equal(v, before[k])}
    assert changed, "nothing trained"
    assert all("health_projector" in k or "action_queries" in k for k in changed), sorted(changed)
    assert any("health_projector" in k for k in changed) and any("action_queries" in k for k in changed)


def test_a_residual_from_a_base_starts_as_the_base_and_trains_alone(dataset_root, tmp_path):
    base_dir = tmp_path / "base"
    _base(dataset_root).save_pretrained(base_dir)
    base = HealthConditionedVLA.from_pretrained(base_dir)
    policy = HealthConditionedVLA.from_base(base_dir, health_residual=True).eval()
    batch = batch_to_tensordict(next(iter(make_dataloader(open_training_dataset(dataset_root), batch_size=4, shuffle=False))))
    batch[HEALTH_KEY][:, 5] = 0.5
    with torch.no_grad():  # one attention kernel for both (a frozen model with grad enabled takes PyTorch's fused one)
        assert torch.equal(policy(batch.clone())[NORMALIZED_CHUNK_KEY], base(batch.clone())[NORMALIZED_CHUNK_KEY])
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    config = TrainConfig(steps=6, clip_action_targets=False, **CONFIG)
    train(policy, open_training_dataset(dataset_root), config, tmp_path / "run", trainable=["health_residual"])
    changed = {k for k, v in policy.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(".health_residual." in k for k in changed), sorted(changed)


@pytest.mark.parametrize("ema_decay", [None, 0.9])
def test_a_killed_run_resumes_to_the_same_result(dataset_root, tmp_path, ema_decay):
    dataset = open_training_dataset(dataset_root)
    settings = {**CONFIG, "ema_decay": ema_decay}
    train(_base(dataset_root), dataset, TrainConfig(steps=10, **settings), tmp_path / "straight")
    # "Kill" after step 8: keep only its checkpoint, as a crash before step 9 would.
    train(_base(dataset_root), dataset, TrainConfig(steps=8, **settings), tmp_path / "killed")
    shutil.rmtree(tmp_path / "killed" / "model")
    train(_base(dataset_root, seed=123), dataset, TrainConfig(steps=10, **settings), tmp_path / "killed")
    straight, resumed = _weights(tmp_path / "straight" / "model"), _weights(tmp_path / "killed" / "model")
    for name, value in straight.items():
        torch.testing.assert_close(resumed[name], value, rtol=0, atol=0, msg=name)


def test_an_ema_run_trains_as_a_plain_one_and_saves_the_average_of_its_trained_weights(dataset_root, tmp_path):
    dataset = open_training_dataset(dataset_root)
    start = _base(dataset_root).state_dict()
    plain = _weights(train(_base(dataset_root), dataset, TrainConfig(steps=8, **CONFIG), tmp_path / "plain").model_dir)
    averaged_run = train(_base(dataset_root), dataset, TrainConfig(steps=8, ema_decay=0.9, **CONFIG), tmp_path / "ema")
    averaged = _weights(averaged_run.model_dir)
    # The optimiser's weights (what the checkpoint resumes from) are the plain run's; the saved model is the average.
    last_checkpoint = tmp_path / "ema" / "checkpoints" / "step-0000008"
    for name, value in _weights(last_checkpoint).items():
        torch.testing.assert_close(value, plain[name], rtol=0, atol=0, msg=name)
    moved = [name for name, value in plain.items() if not torch.equal(value, start[name])]
    assert moved
    for name in moved:
        assert not torch.equal(averaged[name], plain[name]), name
        assert not torch.equal(averaged[name], start[name]), name
    for name in set(plain) - set(moved):
        assert torch.equal(averaged[name], plain[name]), name


def test_parameter_ema_follows_its_warmed_up_decay():
    weight = torch.nn.Parameter(torch.zeros(2))
    ema = ParameterEMA([("weight", weight)], decay=0.5)
    expected = torch.zeros(2)
    for value in (1.0, 2.0, 3.0, 4.0):
        rate = min(0.5, (1 + ema.updates) / (10 + ema.updates))
        with torch.no_grad():
            weight.fill_(value)
        ema.update()
        expected = rate * expected + (1 - rate) * value
        torch.testing.assert_close(ema.average["weight"], expected)
    with ema.swapped_in():
        torch.testing.assert_close(weight.detach(), expected)
    assert torch.equal(weight.detach(), torch.full((2,), 4.0))
    restored = ParameterEMA([("weight", weight)], decay=0.5)
    restored.load_state_dict(ema.state_dict())
    assert restored.updates == 4 and torch.equal(restored.average["weight"], ema.average["weight"])
    with pytest.raises(ValueError, match="other parameters"):
        ParameterEMA([("bias", weight)], decay=0.5).load_state_dict(ema.state_dict())
    with pytest.raises(ValueError, match="decay"):
        ParameterEMA([("weight", weight)], decay=1.0)


def test_fine_tuning_initialises_its_new_modules_from_the_training_seed(dataset_root, tmp_path):
    _base(dataset_root).save_pretrained(tmp_path / "base")
    dataset = open_training_dataset(dataset_root)
    models = []
    for run, leftover_seed in (("first", 1), ("second", 2)):
        torch.manual_seed(leftover_seed)  # whatever state the caller's RNG is in
        result = fine_tune(tmp_path / "base", [dataset], MethodConfig(), TrainConfig(steps=2, **CONFIG), tmp_path / run)
        models.append(_weights(result.model_dir))
    for name, value in models[0].items():
        torch.testing.assert_close(models[1][name], value, rtol=0, atol=0, msg=name)


def test_resume_with_other_settings_is_refused(dataset_root, tmp_path):
    dataset = open_training_dataset(dataset_root)
    train(_base(dataset_root), dataset, TrainConfig(steps=4, **CONFIG), tmp_path)
    with pytest.raises(ValueError, match="lr"):
        train(_base(dataset_root), dataset, TrainConfig(steps=8, **{**CONFIG, "lr": 1e-4}), tmp_path)


def test_a_checkpoint_from_before_a_setting_existed_resumes_with_its_default(dataset_root, tmp_path):
    dataset = open_training_dataset(dataset_root)
    train(_base(dataset_root), dataset, TrainConfig(steps=4, **CONFIG), tmp_path)
    for state_path in (tmp_path / "checkpoints").glob(f"*/{TRAINER_STATE}"):
        state = torch.load(state_path, weights_only=False)
        del state["config"]["clip_action_targets"]  # written before the setting existed
        torch.save(state, state_path)
        (state_path.parent / CHECKSUMS).unlink()  # and before checkpoints recorded checksums
    with pytest.raises(ValueError, match="clip_action_targets"):
        train(_base(dataset_root), dataset, TrainConfig(steps=8, clip_action_targets=False, **CONFIG), tmp_path)
    assert train(_base(dataset_root), dataset, TrainConfig(steps=8, **CONFIG), tmp_path).steps == 8


def test_a_decay_added_on_resume_gives_the_run_with_that_decay(dataset_root, tmp_path):
    dataset = open_training_dataset(dataset_root)
    decayed = {**CONFIG, "decay_step": 8, "decay_factor": 0.1}
    train(_base(dataset_root), dataset, TrainConfig(steps=12, **decayed), tmp_path / "straight")
    train(_base(dataset_root), dataset, TrainConfig(steps=8, **CONFIG), tmp_path / "extended")
    train(_base(dataset_root), dataset, TrainConfig(steps=12, **decayed), tmp_path / "extended")
    straight, extended = _weights(tmp_path / "straight" / "model"), _weights(tmp_path / "extended" / "model")
    for name, value in straight.items():
        torch.testing.assert_close(extended[name], value, rtol=0, atol=0, msg=name)
    # A decay that would have changed steps already taken cannot be added.
    with pytest.raises(ValueError, match="decay_step"):
        train(_base(dataset_root), dataset, TrainConfig(steps=16, **{**decayed, "decay_step": 4}), tmp_path / "extended")


def _episodes_of(dataset, frames) -> set[int]:
    episode = dataset.hf_dataset.select_columns(["episode_index"]).with_format("torch")[:]["episode_index"]
    return set(episode[list(frames)].tolist())


def test_held_out_episodes_share_no_episode_with_training(dataset_root):
    dataset = open_training_dataset(dataset_root)
    training, validation = hold_out_episodes(dataset, 1, seed=0)
    assert sorted(training.indices + validation.indices) == list(range(len(dataset)))
    assert len(_episodes_of(dataset, validation.indices)) == 1
    assert not _episodes_of(dataset, validation.indices) & _episodes_of(dataset, training.indices)
    aggregate = ConcatDataset([dataset, dataset])  # episodes are counted over every part
    training, validation = hold_out_episodes(aggregate, 3, seed=1)
    assert sorted(training.indices + validation.indices) == list(range(len(aggregate)))
    assert len(validation) > len(dataset)  # three of the four episodes, each at least as long as one of dataset's
    assert hold_out_episodes(dataset, 0) == (dataset, None)
    with pytest.raises(ValueError, match="cannot hold out 2 of the dataset's 2 episodes"):
        hold_out_episodes(dataset, 2)
    with pytest.raises(ValueError, match="validation_episodes must be >= 0"):
        TrainConfig(validation_episodes=-1)


def test_validation_loss_is_logged_without_changing_training(dataset_root, tmp_path):
    dataset = open_training_dataset(dataset_root)
    validated = {**CONFIG, "validation_episodes": 1, "validate_every": 4}
    result = train(_base(dataset_root), dataset, TrainConfig(steps=10, **validated), tmp_path / "straight")
    state = torch.load(tmp_path / "straight" / "checkpoints" / "step-0000010" / TRAINER_STATE, weights_only=False)
    assert [step for step, _ in state["validation_history"]] == [0, 4, 8, 10]
    assert result.validation_loss == state["validation_history"][-1][1] < state["validation_history"][0][1]
    # Validating at other steps leaves the training run as it was, and so does a kill and resume.
    train(_base(dataset_root), dataset, TrainConfig(steps=10, **{**validated, "validate_every": 3}), tmp_path / "every3")
    train(_base(dataset_root), dataset, TrainConfig(steps=8, **validated), tmp_path / "killed")
    shutil.rmtree(tmp_path / "killed" / "model")
    train(_base(dataset_root, seed=123), dataset, TrainConfig(steps=10, **validated), tmp_path / "killed")
    resumed = torch.load(tmp_path / "killed" / "checkpoints" / "step-0000010" / TRAINER_STATE, weights_only=False)
    assert resumed["validation_history"] == state["validation_history"]
    straight = _weights(tmp_path / "straight" / "model")
    for other in ("every3", "killed"):
        for name, value in _weights(tmp_path / other / "model").items():
            torch.testing.assert_close(value, straight[name], rtol=0, atol=0, msg=f"{other}: {name}")


def test_batches_depend_only_on_seed_and_index():
    full = list(StepBatchSampler(50, 8, seed=3, start=0, stop=20))
    tail = list(StepBatchSampler(50, 8, seed=3, start=13, stop=20))
    assert tail == full[13:]
    assert sorted(sum(full[:6], [])) == sorted(set(sum(full[:6], [])))  # one epoch holds no repeats


def test_base_checkpoint_of_another_config_is_rejected(dataset_root, tmp_path):
    conditioned = HealthConditionedVLA(HealthVLAConfig(**{**TINY.__dict__, "use_health": True}))
    conditioned.save_pretrained(tmp_path / "conditioned")
    with pytest.raises(ValueError, match="already health-conditioned"):
        HealthConditionedVLA.from_base(tmp_path / "conditioned")
    _base(dataset_root).save_pretrained(tmp_path / "base")
    manifest = json.loads((tmp_path / "base" / "config.json").read_text())
    manifest["config"]["backbone"]["num_action_queries"] = 5  # the weights hold 4 queries
    (tmp_path / "base" / "config.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="shape mismatch.*action_queries"):
        HealthConditionedVLA.from_base(tmp_path / "base")


def test_data_that_would_not_fit_is_read_from_its_videos_unless_memory_is_required(dataset_root, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("hvla.data.reading.available_memory_bytes", lambda: 10_000)
    with pytest.raises(ValueError, match=r"--train\.data_in_memory true: the training data's decoded frames would take"):
        train(_base(dataset_root), open_training_dataset(dataset_root), TrainConfig(steps=2, data_in_memory=True, **CONFIG), tmp_path / "a")
    dataset = open_training_dataset(dataset_root)
    train(_base(dataset_root), dataset, TrainConfig(steps=2, **CONFIG), tmp_path / "b")
    assert dataset.in_memory is None and "reading the training data from its videos" in capsys.readouterr().out
