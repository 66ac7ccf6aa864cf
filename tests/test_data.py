"""Recording rollouts as LeRobot v3 datasets and reading them back (hvla.data)."""

import json
import os
import subprocess
import sys
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"  # before huggingface_hub is imported: nothing may reach the hub

import numpy as np
import pandas as pd
import pytest
import torch
from lerobot.datasets import LeRobotDataset, aggregate_stats
from tensordict import TensorDict
from torch.utils.data import ConcatDataset

from hvla.data import (
    HEALTHY,
    SEVERAL_JOINTS,
    EpisodeMetadata,
    EpisodeWriter,
    RecordingConfig,
    Source,
    hold_out_episodes,
    keep_data_in_memory,
    load_quantile_stats,
    make_dataloader,
    open_training_dataset,
    read_episode_metadata,
)
from hvla.data.features import ACTION_EXECUTED, EXECUTED_ACTION_KEY
from hvla.data.synthetic import synthetic_rollout
from hvla.keys import CHUNK_SIZE

SIZE = 32
STAT_NAMES = ("min", "max", "mean", "std", "count", "q01", "q99")
J3_HALF = (1.0, 1.0, 1.0, 0.5, 1.0, 1.0, 1.0)
TELEOP_J3 = EpisodeMetadata(task_id=4, init_state_id=7, source=Source.TELEOP, degraded_joint=3, weakness=0.5)


def make_rollout(length: int, seed: int, success: bool = True, offset: float = 0.0) -> TensorDict:
    """A synthetic [T] rollout with J3 at 0.5 and smooth images that video keeps."""
    return synthetic_rollout(length, SIZE, seed, health=J3_HALF, success=success, state_offset=offset)


def record(root, rollouts, metadata=TELEOP_J3, **config) -> list[int | None]:
    with EpisodeWriter(RecordingConfig(root, image_size=(SIZE, SIZE), **config)) as writer:
        return [writer.add_episode(rollout, metadata) for rollout in rollouts]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A video dataset of two episodes (12 and 10 frames) and the rollouts written to it."""
    root = tmp_path_factory.mktemp("recorded") / "dataset"
    rollouts = [make_rollout(12, seed=0), make_rollout(10, seed=1)]
    record(root, rollouts)
    return root, rollouts


def test_action_chunks_are_padded_at_true_episode_ends(recorded):
    root, rollouts = recorded
    dataset = open_training_dataset(root)
    assert (dataset.num_episodes, len(dataset)) == (2, 22)
    index = 0
    for rollout in rollouts:
        length = rollout.batch_size[0]
        for step in range(length):
            item = dataset[index]
            future = [step + k for k in range(CHUNK_SIZE)]
            assert item["action_is_pad"].tolist() == [t >= length for t in future]
            # LeRobot clamps padded positions to the episode's last frame: they repeat its action.
            torch.testing.assert_close(item["action"], rollout["action"][[min(t, length - 1) for t in future]])
            torch.testing.assert_close(item["observation.state"], rollout["observation", "state"][step])
            torch.testing.assert_close(item["observation.health"], rollout["observation", "health"][step])
            torch.testing.assert_close(item["observation.joint_pos"], rollout["observation", "joint_pos"][step])
            torch.testing.assert_close(item["observation.joint_vel"], rollout["observation", "joint_vel"][step])
            image = item["observation.images.agentview"]
            assert image.shape == (3, SIZE, SIZE) and image.dtype == torch.float32
            original = rollout["observation", "image", "agentview"][step] / 255
            assert (image - original).abs().mean() < 0.05  # lossy video, but the same picture
            index += 1


def test_chunk_targets_stop_after_a_frame_the_env_did_not_execute(tmp_path):
    # A DAgger rollout: the expert's labels are recorded, the policy drove steps 3-5 (a different action).
    rollout = make_rollout(12, seed=3)
    executed = rollout["action"].clone()
    executed[3:6] += 0.5
    rollout[EXECUTED_ACTION_KEY] = executed
    plain = make_rollout(12, seed=4)
    record(tmp_path / "dataset", [rollout, plain], use_videos=False)
    dataset = open_training_dataset(tmp_path / "dataset")
    assert [bool(flag) for flag in dataset.hf_dataset["action_executed"][:12]] == [step not in (3, 4, 5) for step in range(12)]
    for step in range(12):
        item = dataset[step]
        assert ACTION_EXECUTED not in item
        future = [step + k for k in range(CHUNK_SIZE)]
        # Step k of the target is kept while steps 0..k-1 were executed as recorded (step 0 always).
        kept = [k == 0 or all(t < 12 and t not in (3, 4, 5) for t in future[:k]) for k in range(CHUNK_SIZE)]
        assert item["action_is_pad"].tolist() == [t >= 12 or not keep for t, keep in zip(future, kept)]
        torch.testing.assert_close(item["action"], rollout["action"][[min(t, 11) for t in future]])
    # Episodes without a separate executed action keep every step of their chunks.
    assert not any(dataset[12 + step]["action_is_pad"][: 12 - step].any() for step in range(12))


def test_dagger_episodes_recorded_without_the_executed_flag_are_refused(tmp_path):
    root = tmp_path / "dataset"
    labelled = EpisodeMetadata(task_id=0, init_state_id=0, source=Source.EXPERT_LABELLED, degraded_joint=2, weakness=0.5)
    record(root, [make_rollout(6, seed=5)], metadata=labelled, use_videos=False)
    open_training_dataset(root)
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    del info["features"][ACTION_EXECUTED]  # as recorded before that feature existed
    info_path.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="DAgger episodes recorded before"):
        open_training_dataset(root)


def test_image_mode_stores_exact_pixels(tmp_path):
    rollout = make_rollout(6, seed=2)
    record(tmp_path / "dataset", [rollout], use_videos=False)
    dataset = open_training_dataset(tmp_path / "dataset")
    assert dataset.meta.features["observation.images.wrist"]["dtype"] == "image"
    for step in range(6):
        decoded = (dataset[step]["observation.images.wrist"] * 255).round().to(torch.uint8)
        assert torch.equal(decoded, rollout["observation", "image", "wrist"][step])


def test_episode_metadata_survives_resume(tmp_path):
    root = tmp_path / "dataset"
    healthy = EpisodeMetadata(task_id=1, init_state_id=0, source=Source.POLICY)
    several = EpisodeMetadata(task_id=2, init_state_id=3, source=Source.SCRIPTED, degraded_joint=SEVERAL_JOINTS, weakness=0.7)
    first = [make_rollout(8, seed=0), make_rollout(9, seed=1, success=False)]
    assert record(root, first[:1], TELEOP_J3) == [0]
    assert record(root, first[1:], healthy) == [1]
    degrading_midway = make_rollout(10, seed=2)
    degrading_midway["observation", "health"][5:, 1] = 0.2  # health changes during the episode
    with EpisodeWriter(RecordingConfig(root, image_size=(SIZE, SIZE))) as writer:
        assert writer.num_episodes == 2
        assert writer.add_episode([degrading_midway[t] for t in range(10)], several) == 2  # as step TDs

    table = read_episode_metadata(root)
    assert table.index.tolist() == [0, 1, 2]
    assert table["length"].tolist() == [8, 9, 10]
    assert table["task_id"].tolist() == [4, 1, 2]
    assert table["init_state_id"].tolist() == [7, 0, 3]
    assert table["degraded_joint"].tolist() == [3, HEALTHY, SEVERAL_JOINTS]
    np.testing.assert_allclose(table["weakness"], [0.5, 0.0, 0.7], rtol=1e-6)
    assert table["source"].tolist() == ["teleop", "policy", "scripted"]
    assert table["success"].tolist() == [True, False, True]
    assert table["task"].tolist() == ["put the bowl on the plate"] * 3
    np.testing.assert_array_equal(table.loc[2, "init_health"], degrading_midway["observation", "health"][0].numpy())

    dataset = LeRobotDataset("hvla/local", root=root)
    last = dataset[len(dataset) - 1]
    assert last["meta.init_health"][1] == 1.0 and last["observation.health"][1] == pytest.approx(0.2)
    assert last["meta.source"].item() == Source.SCRIPTED


def test_resume_refuses_a_dataset_with_other_features(tmp_path):
    EpisodeWriter(RecordingConfig(tmp_path / "dataset", image_size=(SIZE, SIZE))).close()
    with pytest.raises(ValueError, match="observation.images.agentview"):
        EpisodeWriter(RecordingConfig(tmp_path / "dataset", image_size=(64, 64)))


def test_interrupted_collection_keeps_saved_episodes(tmp_path):
    root = tmp_path / "dataset"
    with (
        pytest.raises(KeyboardInterrupt),
        EpisodeWriter(RecordingConfig(root, image_size=(SIZE, SIZE))) as writer,
    ):
        writer.add_episode(make_rollout(8, seed=0), TELEOP_J3)
        writer.add_episode(make_rollout(9, seed=1), TELEOP_J3)
        raise KeyboardInterrupt  # Ctrl-C while the next episode is being collected
    dataset = open_training_dataset(root)
    assert (dataset.num_episodes, len(dataset)) == (2, 17)
    assert dataset[16]["action_is_pad"].tolist() == [False] + [True] * (CHUNK_SIZE - 1)
    assert set(load_quantile_stats(root)) == {"observation.state", "observation.health", "action"}


def _failing_add_frame(monkeypatch, exception: BaseException, at_call: int) -> None:
    """Make ``LeRobotDataset.add_frame`` raise ``exception`` at its ``at_call``-th call."""
    add_frame = LeRobotDataset.add_frame
    calls = []

    def add_frame_or_fail(self, frame):
        calls.append(frame)
        if len(calls) == at_call:
            monkeypatch.setattr(LeRobotDataset, "add_frame", add_frame)
            raise exception
        add_frame(self, frame)

    monkeypatch.setattr(LeRobotDataset, "add_frame", add_frame_or_fail)


def test_failure_while_saving_an_episode_loses_only_that_episode(tmp_path, monkeypatch):
    with EpisodeWriter(RecordingConfig(tmp_path / "dataset", image_size=(SIZE, SIZE))) as writer:
        writer.add_episode(make_rollout(8, seed=0), TELEOP_J3)
        _failing_add_frame(monkeypatch, RuntimeError("disk full"), at_call=5)
        with pytest.raises(RuntimeError, match="disk full"):
            writer.add_episode(make_rollout(9, seed=1), TELEOP_J3)
        assert writer.add_episode(make_rollout(11, seed=2), TELEOP_J3) == 1  # no stale frames
    assert read_episode_metadata(tmp_path / "dataset")["length"].tolist() == [8, 11]


def test_interruption_while_saving_an_episode_keeps_earlier_ones(tmp_path, monkeypatch):
    root = tmp_path / "dataset"
    _failing_add_frame(monkeypatch, KeyboardInterrupt(), at_call=8 + 5)  # 5th frame of episode 1
    with pytest.raises(KeyboardInterrupt):
        record(root, [make_rollout(8, seed=0), make_rollout(9, seed=1)])
    assert read_episode_metadata(root)["length"].tolist() == [8]

    assert record(root, [make_rollout(11, seed=2)]) == [1]
    dataset = open_training_dataset(root)
    assert (dataset.num_episodes, len(dataset)) == (2, 19)
    assert dataset[18]["frame_index"].item() == 10


def test_successful_only_reads_the_successful_episodes_and_holds_out_among_them(tmp_path):
    root = tmp_path / "dataset"
    record(root, [make_rollout(8, seed=0), make_rollout(9, seed=1, success=False), make_rollout(11, seed=2)])
    assert len(open_training_dataset(root)) == 28
    dataset = open_training_dataset(root, successful_only=True)
    assert (dataset.num_episodes, len(dataset)) == (2, 19)
    assert dataset[8]["episode_index"].item() == 2 and dataset[8]["frame_index"].item() == 0
    training, validation = hold_out_episodes(ConcatDataset([dataset, dataset]), 1, seed=0)
    assert sorted(training.indices + validation.indices) == list(range(38))
    assert len(validation) in (8, 11)
    assert len({item["episode_index"].item() for item in validation}) == 1
    failed = tmp_path / "failed"
    record(failed, [make_rollout(8, seed=0, success=False)])
    with pytest.raises(ValueError, match="holds no successful episode"):
        open_training_dataset(failed, successful_only=True)


def _drop(key):
    return lambda rollout: rollout.exclude(key)


def _set(key, value):
    def mutate(rollout):
        rollout.set(key, value(rollout.get(key)))
        return rollout

    return mutate


def _health_at(step, value):
    def mutate(rollout):
        rollout["observation", "health"][step, 0] = value
        return rollout

    return mutate


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (
            _drop(("observation", "health")),
            r"\('observation', 'health'\) \(LeRobot feature 'observation.health'\)",
        ),
        (_drop(("next", "success")), "success"),
        (_drop("language_instruction"), "language_instruction"),
        (_set(("observation", "state"), lambda state: state.double()), "'observation.state'.*got float64"),
        (
            _set(("observation", "image", "wrist"), lambda image: image.float()),
            "'observation.images.wrist'.*float32",
        ),
        (
            _set(("observation", "image", "wrist"), lambda image: image.permute(0, 2, 3, 1)),
            "observation.images.wrist",
        ),
        (_set("action", lambda action: action[:, :6]), "'action'.*shape \\(6,\\)"),
        (_set(("observation", "health"), lambda health: health[:, :6]), "observation.health"),
        (_health_at(3, 1.5), "observation.health at step 3 must lie in \\[0, 1\\]"),
        (_health_at(2, float("nan")), "observation.health at step 2 must be finite"),
    ],
    ids=[
        "no-health",
        "no-success",
        "no-instruction",
        "state-float64",
        "image-float",
        "image-hwc",
        "action-6",
        "health-6",
        "health-above-1",
        "health-nan",
    ],
)
def test_invalid_steps_are_rejected_before_anything_is_written(tmp_path, mutate, message):
    with EpisodeWriter(RecordingConfig(tmp_path / "dataset", image_size=(SIZE, SIZE))) as writer:
        with pytest.raises(ValueError, match=message):
            writer.add_episode(mutate(make_rollout(6, seed=0)), TELEOP_J3)
        assert writer.num_episodes == 0
        assert writer.add_episode(make_rollout(5, seed=1), TELEOP_J3) == 0
    assert read_episode_metadata(tmp_path / "dataset")["length"].tolist() == [5]


@pytest.mark.parametrize(
    "fields",
    [{"degraded_joint": 7, "weakness": 0.5}, {"degraded_joint": 2, "weakness": 1.5}, {"weakness": 0.3}],
    ids=["joint-7", "weakness-1.5", "healthy-but-weak"],
)
def test_invalid_episode_metadata_is_rejected(fields):
    with pytest.raises(ValueError):
        EpisodeMetadata(task_id=0, init_state_id=0, source=Source.TELEOP, **fields)


def _exact_quantiles(rollouts, key):
    values = torch.cat([rollout[key] for rollout in rollouts]).numpy()
    return {
        name: torch.as_tensor(np.quantile(values, q, axis=0), dtype=torch.float32) for name, q in (("q01", 0.01), ("q99", 0.99))
    }


def test_stored_quantiles_are_exact_and_recomputed_after_resume(tmp_path):
    root = tmp_path / "dataset"
    rollouts = [
        make_rollout(12, seed=0),
        make_rollout(15, seed=1, offset=5.0),
        make_rollout(10, seed=2, offset=-3.0),
    ]
    record(root, rollouts)

    stored = load_quantile_stats(root)
    for name, key in [
        ("observation.state", ("observation", "state")),
        ("action", "action"),
        ("observation.health", ("observation", "health")),
    ]:
        for q, value in _exact_quantiles(rollouts, key).items():
            torch.testing.assert_close(stored[name][q], value)
    # What LeRobot stores (its aggregate of per-episode stats) is far from the true quantiles.
    episodes = pd.read_parquet(root / "meta" / "episodes")
    per_episode = [
        {"observation.state": {stat: np.asarray(row[f"stats/observation.state/{stat}"]) for stat in STAT_NAMES}}
        for _, row in episodes.iterrows()
    ]
    lerobot_q01 = aggregate_stats(per_episode)["observation.state"]["q01"]
    assert np.abs(lerobot_q01 - stored["observation.state"]["q01"].numpy()).max() > 0.5

    rollouts.append(make_rollout(9, seed=3, offset=10.0))
    record(root, rollouts[-1:])
    stored = load_quantile_stats(root)
    for q, value in _exact_quantiles(rollouts, ("observation", "state")).items():
        torch.testing.assert_close(stored["observation.state"][q], value)


def test_keep_only_successful_discards_failed_episodes(tmp_path):
    root = tmp_path / "dataset"
    config = RecordingConfig(root, image_size=(SIZE, SIZE), keep_only_successful=True)
    with EpisodeWriter(config) as writer:
        saved = [
            writer.add_episode(make_rollout(6, seed=i, success=i != 1), EpisodeMetadata(i, 0, Source.POLICY)) for i in range(3)
        ]
        assert writer.num_discarded == 1
    assert saved == [0, None, 1]
    table = read_episode_metadata(root)
    assert table["task_id"].tolist() == [0, 2]
    assert table["success"].all()


def test_training_dataset_requires_the_cameras(tmp_path):
    features = {
        name: {"dtype": "float32", "shape": (size,), "names": None} for name, size in [("observation.state", 8), ("action", 7)]
    }
    dataset = LeRobotDataset.create("hvla/local", fps=20, features=features, root=tmp_path / "plain", use_videos=False)
    for _ in range(3):
        dataset.add_frame({"observation.state": np.zeros(8, np.float32), "action": np.zeros(7, np.float32), "task": "t"})
    dataset.save_episode()
    dataset.finalize()
    has = r"no observation\.images\.agentview, observation\.images\.wrist; it has \['action', 'observation\.state'\]"
    with pytest.raises(ValueError, match=has):
        open_training_dataset(tmp_path / "plain")
    with pytest.raises(FileNotFoundError, match="info.json"):
        open_training_dataset(tmp_path / "missing")


def test_dataloader_workers_read_what_the_parent_reads(recorded):
    root, _ = recorded
    dataset = open_training_dataset(root)
    expected = torch.stack([dataset[i]["action"] for i in range(len(dataset))])  # parent decodes first
    loader = make_dataloader(dataset, batch_size=5, num_workers=2, shuffle=False)
    batches = list(loader)
    torch.testing.assert_close(torch.cat([batch["action"] for batch in batches]), expected)
    assert batches[0]["observation.images.wrist"].shape == (5, 3, SIZE, SIZE)


def _same_items(first, second) -> None:
    assert len(first) == len(second)
    for index in range(len(first)):
        a, b = first[index], second[index]
        assert a.keys() == b.keys()
        for key, value in a.items():
            if isinstance(value, torch.Tensor):
                assert value.dtype == b[key].dtype and torch.equal(value, b[key]), (index, key)
            else:
                assert value == b[key], (index, key)


def test_data_held_in_memory_reads_the_items_the_videos_give(tmp_path):
    rollout = make_rollout(12, seed=3)
    rollout[EXECUTED_ACTION_KEY] = rollout["action"].clone()
    rollout[EXECUTED_ACTION_KEY][3:6] += 0.5  # a DAgger episode: its chunks stop at step 3
    record(tmp_path / "dataset", [rollout, make_rollout(10, seed=4), make_rollout(9, seed=5)])

    def opened() -> ConcatDataset:  # a whole dataset, and a subset of its episodes (other index mapping)
        root = tmp_path / "dataset"
        return ConcatDataset([open_training_dataset(root), open_training_dataset(root, episodes=[0, 2])])

    held = opened()
    assert keep_data_in_memory(held) >= 2 * (12 + 10 + 9 + 12 + 9) * 3 * SIZE * SIZE
    assert all(part.in_memory is not None for part in held.datasets)
    _same_items(opened(), held)
    expected = next(iter(make_dataloader(opened(), batch_size=len(held), shuffle=False)))
    batches = list(make_dataloader(held, batch_size=7, num_workers=2, shuffle=False))  # forked workers share it
    for key in ("observation.images.agentview", "action", "action_is_pad"):
        assert torch.equal(torch.cat([batch[key] for batch in batches]), expected[key])


def test_data_that_would_not_fit_in_memory_is_refused_before_any_decoding(recorded, monkeypatch):
    root, _ = recorded
    dataset = open_training_dataset(root)
    monkeypatch.setattr("hvla.data.reading.available_memory_bytes", lambda: 10_000)
    with pytest.raises(ValueError, match=r"decoded frames would take .* of the 0.0 GiB of memory available"):
        keep_data_in_memory(dataset)
    assert dataset.in_memory is None


def test_an_unfinished_dataset_is_an_error_naming_it_not_a_hub_download(tmp_path):
    with pytest.raises(FileNotFoundError, match="no LeRobot dataset at .*missing"):
        open_training_dataset(tmp_path / "nothing")
    root = tmp_path / "dataset"
    record(root, [make_rollout(8, seed=0)])
    for name in ("hvla_commit.json", "meta/episodes/chunk-000/file-000.parquet"):
        (root / name).unlink()  # as an older hvla killed before finalize left it
    with pytest.raises(ValueError, match=f"dataset at {root} was never finalized.*move the folder away"):
        open_training_dataset(root)
    with pytest.raises(ValueError, match="never finalized"):
        EpisodeWriter(RecordingConfig(root, image_size=(SIZE, SIZE)))


def test_a_writer_refuses_a_dataset_another_live_writer_records(tmp_path):
    root = tmp_path / "dataset"
    with EpisodeWriter(RecordingConfig(root, image_size=(SIZE, SIZE))) as writer:
        writer.add_episode(make_rollout(8, seed=0), TELEOP_J3)
        other = subprocess.run(
            [sys.executable, "-c", f"from hvla.data import *; EpisodeWriter(RecordingConfig({str(root)!r}, image_size=({SIZE}, {SIZE})))"],
            capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
        )  # fmt: skip
    assert other.returncode != 0 and "another process is recording into" in other.stderr
    assert open_training_dataset(root).num_episodes == 1
