"""Damaged training checkpoints: each fault falls back to the previous checkpoint with a warning or
fails naming the file, and a run resumed after a fallback ends where an undamaged one does."""

import shutil
from pathlib import Path

import pytest
import torch
from test_training import CONFIG, _base, _weights, dataset_root  # noqa: F401 (a fixture)

from hvla.data import open_training_dataset
from hvla.modules.policy import read_checkpoint
from hvla.trainers import TRAINER_STATE, TrainConfig, train
from hvla.trainers.checkpointing import CorruptCheckpointError, latest_checkpoint, load_checkpoint

STEPS = 8  # checkpoints at steps 4 and 8 (CONFIG's checkpoint_every)


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip_a_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def _weights_file(checkpoint: Path) -> Path:
    return next(checkpoint.glob("model-*.safetensors"))


FAULTS = {
    "truncated weights": lambda checkpoint: _truncate(_weights_file(checkpoint)),
    "a flipped byte in the weights": lambda checkpoint: _flip_a_byte(_weights_file(checkpoint)),
    "truncated trainer state": lambda checkpoint: _truncate(checkpoint / TRAINER_STATE),
    "a flipped byte in the trainer state": lambda checkpoint: _flip_a_byte(checkpoint / TRAINER_STATE),
}


@pytest.fixture(scope="module")
def trained(dataset_root, tmp_path_factory) -> Path:  # noqa: F811
    """A finished run with its two checkpoints (steps 4 and 8)."""
    out = tmp_path_factory.mktemp("faults") / "run"
    train(_base(dataset_root), open_training_dataset(dataset_root), TrainConfig(steps=STEPS, **CONFIG), out)
    return out


def _copy(trained: Path, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(trained, out)
    return out


def test_only_the_latest_two_checkpoints_are_kept(dataset_root, tmp_path):  # noqa: F811
    train(_base(dataset_root), open_training_dataset(dataset_root), TrainConfig(steps=12, **CONFIG), tmp_path)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["step-0000008", "step-0000012"]
    assert (tmp_path / "latest").read_text() == "step-0000012"


@pytest.mark.parametrize("fault", FAULTS)
def test_a_damaged_latest_checkpoint_falls_back_to_the_previous(dataset_root, trained, tmp_path, fault):  # noqa: F811
    out = _copy(trained, tmp_path)
    FAULTS[fault](out / "checkpoints" / "step-0000008")
    with pytest.warns(UserWarning, match=r"step-0000008.*resuming from the previous checkpoint .*step-0000004"):
        state = load_checkpoint(out, _base(dataset_root))
    assert state["step"] == 4


def test_a_garbled_latest_pointer_falls_back_to_the_newest_checkpoint(dataset_root, trained, tmp_path):  # noqa: F811
    out = _copy(trained, tmp_path)
    (out / "latest").write_bytes(b"\x00\xffstep-00")
    with pytest.warns(UserWarning, match=r"latest names no checkpoint.*falling back to .*step-0000008"):
        assert latest_checkpoint(out) == out / "checkpoints" / "step-0000008"
    with pytest.warns(UserWarning, match="latest names no checkpoint"):
        assert load_checkpoint(out, _base(dataset_root))["step"] == STEPS


def test_no_intact_checkpoint_fails_naming_each_damaged_file(dataset_root, trained, tmp_path):  # noqa: F811
    out = _copy(trained, tmp_path)
    _truncate(out / "checkpoints" / "step-0000008" / TRAINER_STATE)
    _flip_a_byte(_weights_file(out / "checkpoints" / "step-0000004"))
    with pytest.raises(CorruptCheckpointError, match=r"step-0000008/trainer_state.pt.*step-0000004/model-.*delete"):
        load_checkpoint(out, _base(dataset_root))


def test_a_run_resumed_after_a_fallback_ends_as_an_undamaged_one(dataset_root, trained, tmp_path):  # noqa: F811
    out = _copy(trained, tmp_path)
    shutil.rmtree(out / "model")
    _flip_a_byte(_weights_file(out / "checkpoints" / "step-0000008"))
    with pytest.warns(UserWarning, match="resuming from the previous checkpoint"):
        result = train(_base(dataset_root, seed=123), open_training_dataset(dataset_root), TrainConfig(steps=STEPS, **CONFIG), out)
    assert result.steps == STEPS
    undamaged, resumed = _weights(trained / "model"), _weights(out / "model")
    for name, value in undamaged.items():
        torch.testing.assert_close(resumed[name], value, rtol=0, atol=0, msg=name)
    assert load_checkpoint(out, _base(dataset_root))["step"] == STEPS  # the damaged one was replaced


SHIPPED = sorted(path for path in (Path(__file__).parents[1] / "checkpoints").iterdir() if path.is_dir())


@pytest.mark.parametrize("shipped", SHIPPED, ids=lambda path: path.name)
def test_shipped_checkpoints_record_and_match_their_weights_hash(shipped):
    """A shipped model is verified on every load: its manifest names the weights' SHA-256 and its file."""
    manifest, _, digest = read_checkpoint(shipped)
    assert "weights_sha256" in manifest, f"{shipped} records no weights_sha256: re-save it with save_pretrained"
    assert manifest["weights_file"] == f"model-{digest}.safetensors"
