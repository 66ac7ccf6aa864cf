"""Training checkpoints shared by every trainer: write, publish atomically, find, resume.

A checkpoint is a directory ``<output_dir>/checkpoints/<name>/`` holding the policy
(``save_pretrained``), optional extra modules as safetensors files, and ``trainer_state.pt``
(step, settings, optimiser, RNG, history). It is written into a staging directory and published
by atomically replacing the pointer file ``<output_dir>/latest``, so an interrupted save never
damages the previous checkpoint.
"""

import json
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from hvla.modules import HealthConditionedVLA

TRAINER_STATE = "trainer_state.pt"


def publish_checkpoint(output_dir: Path, name: str, write: Callable[[Path], None]) -> Path:
    """Write a checkpoint with ``write(directory)`` into a staging directory, move it to
    ``checkpoints/<name>``, then point ``latest`` at it by an atomic rename; older ones go."""
    checkpoints = output_dir / "checkpoints"
    staging = checkpoints / f".{name}.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    write(staging)
    final = checkpoints / name
    shutil.rmtree(final, ignore_errors=True)
    os.replace(staging, final)
    pointer = output_dir / ".latest.tmp"
    pointer.write_text(name)
    os.replace(pointer, output_dir / "latest")
    for old in checkpoints.iterdir():
        if old.name != name and not old.name.startswith("."):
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
    """The checkpoint directory ``output_dir/latest`` names, or None before the first one."""
    pointer = Path(output_dir) / "latest"
    return Path(output_dir) / "checkpoints" / pointer.read_text().strip() if pointer.is_file() else None


def load_checkpoint(
    output_dir: Path,
    policy: HealthConditionedVLA,
    modules: Mapping[str, nn.Module] | None = None,
    check: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any] | None:
    """Load the latest checkpoint's weights into ``policy`` and ``modules``; returns its trainer state (None: no checkpoint).

    ``check(state)`` runs before any weight is loaded (e.g. :func:`check_same_settings`).
    """
    checkpoint = latest_checkpoint(output_dir)
    if checkpoint is None:
        return None
    state = torch.load(checkpoint / TRAINER_STATE, weights_only=False)
    if check is not None:
        check(state)
    load_policy_weights(policy, checkpoint)
    for filename, module in (modules or {}).items():
        module.load_state_dict(load_file(checkpoint / filename))
    return state


def check_same_settings(output_dir: Path, saved: dict, current: dict, free: Sequence[str]) -> None:
    """Refuse to resume a run whose settings differ (except the ``free`` ones, e.g. its length)."""
    differing = sorted(k for k in current if k not in free and saved.get(k) != current[k])
    if differing:
        changes = ", ".join(f"{k}: {saved.get(k)} vs {current[k]}" for k in differing)
        raise ValueError(f"{output_dir} holds a run with other settings ({changes}); use another output directory or the same settings")


def load_policy_weights(policy: HealthConditionedVLA, checkpoint: Path) -> None:
    """Load a checkpoint directory's weights into ``policy`` (checked against its config)."""
    manifest = json.loads((checkpoint / "config.json").read_text())
    policy.load_checked_state_dict(load_file(checkpoint / manifest["weights_file"]), source=str(checkpoint))
