"""Training checkpoints shared by every trainer: write, publish durably, find, verify, resume.

A checkpoint is a directory ``<output_dir>/checkpoints/<name>/`` holding the policy
(``save_pretrained``), optional extra modules as safetensors files, ``trainer_state.pt`` (step,
settings, optimiser, RNG, history) and ``checksums.json`` (the SHA-256 of every other file). It
is written into a staging directory, flushed to disk, renamed into place and published by
atomically replacing the pointer file ``<output_dir>/latest``; the previous checkpoint is kept
until the next one is published (the newest ``KEEP`` stay). Loading verifies every file: a
damaged latest checkpoint (or a garbled ``latest``) falls back to the previous one with a
warning, and when none is intact the error names each damaged file.
"""

import json
import os
import pickle
import shutil
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load, save_file
from torch import nn

from hvla.io import file_digest, sync_directory
from hvla.modules import HealthConditionedVLA, read_checkpoint

TRAINER_STATE = "trainer_state.pt"
CHECKSUMS = "checksums.json"
#: Published checkpoints kept: the latest and the one before it.
KEEP = 2


class CorruptCheckpointError(ValueError):
    """A checkpoint file is missing, truncated or does not match its recorded checksum."""


def publish_checkpoint(output_dir: Path, name: str, write: Callable[[Path], None]) -> Path:
    """Write a checkpoint with ``write(directory)`` into a staging directory, record its checksums,
    flush it to disk, move it to ``checkpoints/<name>``, point ``latest`` at it by an atomic rename,
    then remove all but the newest ``KEEP``. Names must sort in publication order (zero-padded steps)."""
    checkpoints = output_dir / "checkpoints"
    staging = checkpoints / f".{name}.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    write(staging)
    checksums = {path.name: file_digest(path) for path in sorted(staging.iterdir()) if path.is_file()}
    (staging / CHECKSUMS).write_text(json.dumps(checksums, indent=2))
    for path in staging.iterdir():
        _sync_file(path)
    sync_directory(staging)
    final = checkpoints / name
    shutil.rmtree(final, ignore_errors=True)
    os.replace(staging, final)
    sync_directory(checkpoints)
    pointer = output_dir / ".latest.tmp"
    pointer.write_text(name)
    _sync_file(pointer)
    os.replace(pointer, output_dir / "latest")
    sync_directory(output_dir)
    for old in _published(checkpoints)[KEEP:]:
        if old.name != name:
            shutil.rmtree(old, ignore_errors=True)
    return final


def save_checkpoint(
    output_dir: Path,
    name: str,
    policy: HealthConditionedVLA,
    state: dict[str, Any],
    modules: Mapping[str, nn.Module] | None = None,
) -> Path:
    """Publish a checkpoint of ``policy``, ``state`` (``trainer_state.pt``) and ``modules`` (file name -> module)."""

    def write(directory: Path) -> None:
        policy.save_pretrained(directory)
        for filename, module in (modules or {}).items():
            save_file({k: v.detach().contiguous() for k, v in module.state_dict().items()}, directory / filename)
        torch.save(state, directory / TRAINER_STATE)

    return publish_checkpoint(output_dir, name, write)


def latest_checkpoint(output_dir: str | os.PathLike) -> Path | None:
    """The checkpoint directory ``output_dir/latest`` names, or None before the first one.

    A ``latest`` that names no checkpoint falls back to the newest one present, with a warning.
    """
    candidates = _candidates(Path(output_dir))
    return candidates[0] if candidates else None


def load_checkpoint(
    output_dir: Path,
    policy: HealthConditionedVLA,
    modules: Mapping[str, nn.Module] | None = None,
    check: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any] | None:
    """Load the newest intact checkpoint's weights into ``policy`` and ``modules``; returns its trainer
    state (None: no checkpoint yet).

    Every file is verified first; a damaged checkpoint is skipped for the previous one with a
    warning, and :class:`CorruptCheckpointError` names the damage when none is intact.
    ``check(state)`` runs before any weight is loaded (e.g. :func:`check_same_settings`).
    """
    output_dir = Path(output_dir)
    damaged = []
    for checkpoint in _candidates(output_dir):
        try:
            state, policy_weights, module_weights = _read_verified(checkpoint, modules or {})
        except CorruptCheckpointError as err:
            damaged.append(str(err))
            continue
        if damaged:
            warnings.warn(f"{'; '.join(damaged)}: resuming from the previous checkpoint {checkpoint}", stacklevel=2)
        if check is not None:
            check(state)
        policy.load_checked_state_dict(policy_weights, source=str(checkpoint))
        for filename, module in (modules or {}).items():
            module.load_state_dict(module_weights[filename])
        return state
    if damaged:
        raise CorruptCheckpointError(
            f"no intact checkpoint in {output_dir}: {'; '.join(damaged)}. Restore the files, or delete "
            f"{output_dir / 'checkpoints'} and {output_dir / 'latest'} to train from the start"
        )
    return None


def check_same_settings(output_dir: Path, saved: dict, current: dict, free: Sequence[str]) -> None:
    """Refuse to resume a run whose settings differ (except the ``free`` ones, e.g. its length)."""
    differing = sorted(k for k in current if k not in free and saved.get(k) != current[k])
    if differing:
        changes = ", ".join(f"{k}: {saved.get(k)} vs {current[k]}" for k in differing)
        raise ValueError(
            f"{output_dir} holds a run with other settings ({changes}); use another output directory or the same settings"
        )


def load_policy_weights(policy: HealthConditionedVLA, checkpoint: Path) -> None:
    """Load a checkpoint directory's verified weights into ``policy`` (checked against its config)."""
    policy.load_checked_state_dict(read_checkpoint(checkpoint)[1], source=str(checkpoint))


def _published(checkpoints: Path) -> list[Path]:
    """Published checkpoint directories, newest (by name) first."""
    if not checkpoints.is_dir():
        return []
    return sorted((p for p in checkpoints.iterdir() if p.is_dir() and not p.name.startswith(".")), reverse=True)


def _candidates(output_dir: Path) -> list[Path]:
    """The checkpoint ``latest`` names, then the other published ones, newest first."""
    pointer = output_dir / "latest"
    published = _published(output_dir / "checkpoints")
    if not pointer.is_file() and not published:
        return []
    name = pointer.read_bytes().decode(errors="replace").strip() if pointer.is_file() else None
    named = [p for p in published if p.name == name]
    if not named:
        fallback = f"falling back to {published[0]}" if published else "no checkpoint is left"
        problem = f"names no checkpoint ({name[:40]!r})" if name is not None else "is missing"
        warnings.warn(f"{pointer} {problem}: {fallback}", stacklevel=3)
    return named + [p for p in published if p.name != name]


def _read_verified(
    checkpoint: Path, modules: Mapping[str, nn.Module]
) -> tuple[dict[str, Any], dict[str, torch.Tensor], dict[str, dict[str, torch.Tensor]]]:
    """Trainer state, policy weights and module weights of ``checkpoint``, each file verified."""
    try:
        checksums = json.loads((checkpoint / CHECKSUMS).read_text())
    except FileNotFoundError:
        checksums = {}  # written before checkpoints recorded checksums: only the weights' recorded SHA-256 is checked
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CorruptCheckpointError(f"{checkpoint / CHECKSUMS} is unreadable ({err})") from err
    for filename, digest in checksums.items():
        path = checkpoint / filename
        if not path.is_file():
            raise CorruptCheckpointError(f"{path} is missing")
        if file_digest(path) != digest:
            raise CorruptCheckpointError(f"{path} does not match its checksum in {CHECKSUMS} (truncated or altered)")
    try:
        state = torch.load(checkpoint / TRAINER_STATE, weights_only=False)
        policy_weights = read_checkpoint(checkpoint)[1]
        module_weights = {filename: load((checkpoint / filename).read_bytes()) for filename in modules}
    except (OSError, EOFError, RuntimeError, ValueError, pickle.UnpicklingError, SafetensorError) as err:
        raise CorruptCheckpointError(f"{checkpoint} is unreadable: {err}") from err
    return state, policy_weights, module_weights


def _sync_file(path: Path) -> None:
    with open(path, "rb") as handle:
        os.fsync(handle.fileno())
