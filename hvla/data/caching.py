"""Where recipes cache what they record or play, named after everything that determines it.

A cache directory is reused only by a run that would produce the same content: the same plan and
expert version for recorded data, the same weights for a policy's rollouts or evaluation episodes.
Checkpoints are identified by :func:`checkpoint_id`.
"""

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

from hvla.agents.expert import expert_version
from hvla.data.collection import EpisodeSpec
from hvla.envs import EnvBackend

DATA_CACHE = Path("outputs/data")
EVAL_CACHE = Path("outputs/eval")


def checkpoint_id(checkpoint: Path) -> str:
    """A short hash of a ``save_pretrained`` checkpoint's ``config.json``, which names the weights file
    after a hash of the weights' bytes: it identifies the weights and the configuration together."""
    manifest = Path(checkpoint) / "config.json"
    if not manifest.is_file():
        raise FileNotFoundError(f"no checkpoint at {checkpoint} (missing config.json)")
    return hashlib.sha256(manifest.read_bytes()).hexdigest()[:12]


def backend_prefix(backend: EnvBackend) -> str:
    """What a cache name starts with for episodes of ``backend``: nothing for our suite, ``libero_``
    (``libero_fast_`` with ``fast_render``) for LIBERO-Spatial."""
    if backend == EnvBackend():
        return ""
    return f"{backend.name}_" + ("fast_" if backend.fast_render else "")


def healthy_data_root(clean_per_task: int, noisy_per_task: int, noise: float, backend: EnvBackend = EnvBackend()) -> Path:
    """The pretraining data: healthy expert demonstrations, clean and with DART noise."""
    name = f"{backend_prefix(backend)}healthy_{clean_per_task}_expert{expert_version()}"
    if noisy_per_task > 0:
        name += f"_dart_{noisy_per_task}x{noise:g}"
    return DATA_CACHE / name


def finetune_data_root(
    episodes_per_cell: int,
    healthy_per_task: int,
    execution_noise: float = 0.0,
    policy_first: Path | None = None,
    random_specs: Sequence[EpisodeSpec] = (),
    backend: EnvBackend = EnvBackend(),
) -> Path:
    """The fine-tuning data: one directory per plan and expert version (and per base, for policy-first data);
    ``random_specs`` (a random plan's episodes) are named by their count and a hash of the specs."""
    name = f"{backend_prefix(backend)}finetune_expert{expert_version()}"
    if (episodes_per_cell, healthy_per_task) != (1, 5):
        name += f"_{episodes_per_cell}per_cell_{healthy_per_task}healthy"
    if random_specs:
        specs = json.dumps([dataclasses.asdict(spec) for spec in random_specs]).encode()
        name += f"_random{len(random_specs)}_{hashlib.sha256(specs).hexdigest()[:8]}"
    if execution_noise:
        name += f"_dart{execution_noise:g}"
    if policy_first is not None:
        name += f"_policy_first_{checkpoint_id(policy_first)}"
    return DATA_CACHE / name


def expert_labelled_data_root(data: Path, driver: Path, expert_share: float, policy_first: bool = False) -> Path:
    """The DAgger rollouts of ``driver`` over ``data``'s plan (one directory per driver)."""
    kind = "dagger_policy_first" if policy_first else "dagger"
    return DATA_CACHE / f"{Path(data).name}_{kind}{expert_share:g}_{checkpoint_id(driver)}"


def base_evaluation_dir(base: Path, execute_steps: int | None, backend: EnvBackend = EnvBackend()) -> Path:
    """The frozen base's evaluation episodes: every fine-tuning run of the same base (and re-planning)
    compares against the same episodes, played once."""
    name = f"{backend_prefix(backend)}base_{checkpoint_id(base)}" + (f"_execute{execute_steps}" if execute_steps else "")
    return EVAL_CACHE / "bc_finetune" / name
