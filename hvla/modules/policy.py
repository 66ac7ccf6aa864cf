"""``HealthConditionedVLA``: the policy as a ``TensorDictSequential`` of named TensorDictModules.

Stages and keys (each stage is a TensorDictModule; take any of them into your own pipeline):

    augment_images     ("observation", "image", cam)          -> AUGMENTED_IMAGE_KEY(cam)
                       (training: random crop + jitter; eval: centre crop; see augmentation.py)
    normalize_state    ("observation", "state") [.., 8]      -> NORMALIZED_STATE_KEY
    backbone           AUGMENTED_IMAGE_KEY(cam) uint8 / float [.., 3, H, W] for cam in CAMERAS,
                       "language_instruction"                 -> TASK_FEATURES_KEY,
                                                                 ACTION_QUERY_FEATURES_KEY
    proprio_projector  NORMALIZED_STATE_KEY                   -> PROPRIO_TOKEN_KEY
    health_projector   PROPRIO_TOKEN_KEY, ("observation", "health") [.., 7] (or the ``health_key`` given)
                       (absent when config.use_health=False)  -> PROPRIO_TOKEN_KEY
    action_head        TASK_FEATURES_KEY, ACTION_QUERY_FEATURES_KEY, PROPRIO_TOKEN_KEY
                                                              -> NORMALIZED_CHUNK_KEY [.., 8, 7]
    health_residual    NORMALIZED_CHUNK_KEY, PROPRIO_TOKEN_KEY, ("observation", "health")
                       (only with config.health_residual)     -> NORMALIZED_CHUNK_KEY
    unnormalize_action NORMALIZED_CHUNK_KEY                   -> ("vla_action", "chunk") [.., 8, 7]

Only NORMALIZED_CHUNK_KEY and ("vla_action", "chunk") (env units) are written back to the
input; the intermediate features stay internal, so rollouts do not store them. The BC loss
compares NORMALIZED_CHUNK_KEY with ``normalize_action(dataset chunk)``.

In an env: ``MultiStepActorWrapper(policy, n_steps=8)`` on a batched env with ``InitTracker``
(torchrl 0.14.1's wrapper breaks on batch_size [] envs: its re-plan mask adds a batch dim), or
``TransformedEnv(env, MultiAction.from_vla(stack_rewards=False))``, which works for both. Call
``policy.eval()`` first: in training mode the head adds its stem noise. Calling the policy on a
dataset batch overwrites that batch's ("vla_action", "chunk"): read the target first.
"""

import hashlib
import json
import os
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load, save
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn

from hvla.io import file_digest, write_atomically
from hvla.keys import ACTION_CHUNK_KEY, CAMERAS, HEALTH_KEY, INSTRUCTION_KEY, STATE_KEY, image_key
from hvla.modules.action_head import BridgeAttentionActionHead
from hvla.modules.augmentation import ImageAugmentation
from hvla.modules.backbones import build_backbone
from hvla.modules.configs import HealthVLAConfig
from hvla.modules.normalization import (
    ACTION_STATS_KEY,
    STATE_STATS_KEY,
    BoundsQ99Normalizer,
    GripperConvention,
    feature_statistics,
)
from hvla.modules.projectors import HealthProjector, HealthResidual, ProprioProjector

#: The head's prediction in normalised action space (a root key: ``vla_action`` takes only ``chunk``).
NORMALIZED_CHUNK_KEY: NestedKey = "normalized_action_chunk"
NORMALIZED_STATE_KEY: NestedKey = ("policy_features", "normalized_state")
TASK_FEATURES_KEY: NestedKey = ("policy_features", "task")
ACTION_QUERY_FEATURES_KEY: NestedKey = ("policy_features", "action_queries")
PROPRIO_TOKEN_KEY: NestedKey = ("policy_features", "proprio_token")


def augmented_image_key(camera: str) -> NestedKey:
    return ("policy_features", "image", camera)


#: Fine-tuning default (the paper): only the Health Projector and the action queries train.
PAPER_TRAINABLE_GROUPS: tuple[str, ...] = ("health_projector", "action_queries")
CONFIG_FILE = "config.json"
FORMAT_VERSION = 1
#: Hex digits of the weights' SHA-256 in their file name, ``model-<digest>.safetensors``.
DIGEST_LENGTH = 12
_LOAD_ATTEMPTS = 5


class HealthConditionedVLA(TensorDictSequential):
    """Health-conditioned VLA policy (or, with ``config.use_health=False``, its health-blind twin)."""

    def __init__(self, config: HealthVLAConfig | None = None, health_key: NestedKey = HEALTH_KEY) -> None:
        """``health_key`` is where the health stages read the health vector: the truth (default) or, e.g.,
        ``HEALTH_ESTIMATE_KEY`` written by a :class:`~hvla.modules.HealthEstimator` before the policy."""
        config = config if config is not None else HealthVLAConfig()
        backbone = build_backbone(config.backbone)
        head = config.head
        if (backbone.width, backbone.num_layers) != (head.width, head.num_blocks):
            raise ValueError(
                f"head (width {head.width}, {head.num_blocks} blocks) does not fit the backbone "
                f"(width {backbone.width}, {backbone.num_layers} layers): head block i reads layer i + 1"
            )
        stages: OrderedDict[str, TensorDictModule] = OrderedDict()
        stages["augment_images"] = TensorDictModule(
            ImageAugmentation(config.image_crop_area, config.color_jitter),
            in_keys=[image_key(camera) for camera in CAMERAS],
            out_keys=[augmented_image_key(camera) for camera in CAMERAS],
        )
        stages["normalize_state"] = TensorDictModule(
            BoundsQ99Normalizer(config.state_dim), in_keys=[STATE_KEY], out_keys=[NORMALIZED_STATE_KEY]
        )
        stages["backbone"] = TensorDictModule(
            backbone,
            in_keys=[*(augmented_image_key(camera) for camera in CAMERAS), INSTRUCTION_KEY],
            out_keys=[TASK_FEATURES_KEY, ACTION_QUERY_FEATURES_KEY],
        )
        stages["proprio_projector"] = TensorDictModule(
            ProprioProjector(config.state_dim, head.width), in_keys=[NORMALIZED_STATE_KEY], out_keys=[PROPRIO_TOKEN_KEY]
        )
        if config.use_health:
            stages["health_projector"] = TensorDictModule(
                HealthProjector(config.health_hidden_dim, head.width, config.healthy_anchored),
                in_keys=[PROPRIO_TOKEN_KEY, health_key],
                out_keys=[PROPRIO_TOKEN_KEY],
            )
        stages["action_head"] = TensorDictModule(
            BridgeAttentionActionHead(head),
            in_keys=[TASK_FEATURES_KEY, ACTION_QUERY_FEATURES_KEY, PROPRIO_TOKEN_KEY],
            out_keys=[NORMALIZED_CHUNK_KEY],
        )
        if config.health_residual:
            stages["health_residual"] = TensorDictModule(
                HealthResidual(head.chunk_size, head.action_dim, head.width, config.health_hidden_dim),
                in_keys=[NORMALIZED_CHUNK_KEY, PROPRIO_TOKEN_KEY, health_key],
                out_keys=[NORMALIZED_CHUNK_KEY],
            )
        gripper = (
            GripperConvention(head.action_dim - 1, *config.gripper_open_close, config.binarize_gripper)
            if config.custom_gripper
            else None
        )
        stages["unnormalize_action"] = TensorDictModule(
            BoundsQ99Normalizer(head.action_dim, config.unnormalized_action_dims, inverse=True, gripper=gripper),
            in_keys=[NORMALIZED_CHUNK_KEY],
            out_keys=[ACTION_CHUNK_KEY],
        )
        super().__init__(stages, selected_out_keys=[NORMALIZED_CHUNK_KEY, ACTION_CHUNK_KEY])
        self.config = config

    def stage(self, name: str) -> nn.Module:
        """The plain ``nn.Module`` inside stage ``name`` (e.g. ``"backbone"``, ``"action_head"``)."""
        if name not in self.module:
            raise KeyError(f"no stage {name!r}; stages are {list(self.module)}")
        return self.module[name].module

    # -- normalisation ----------------------------------------------------------------------
    def set_normalization_stats(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """Set q01/q99 from dataset stats ``{"observation.state": {"q01", "q99", ..}, "action": {..}}``.

        Other features and other statistics in ``stats`` are ignored.
        """
        state_q01, state_q99 = feature_statistics(stats, STATE_STATS_KEY)
        action_q01, action_q99 = feature_statistics(stats, ACTION_STATS_KEY)
        self.stage("normalize_state").set_statistics(state_q01, state_q99, STATE_STATS_KEY)
        self.stage("unnormalize_action").set_statistics(action_q01, action_q99, ACTION_STATS_KEY)

    def normalization_stats(self) -> dict[str, dict[str, torch.Tensor]]:
        """The statistics in use, in the shape ``set_normalization_stats`` accepts."""
        return {
            key: {"q01": self.stage(name).q01.clone(), "q99": self.stage(name).q99.clone()}
            for key, name in ((STATE_STATS_KEY, "normalize_state"), (ACTION_STATS_KEY, "unnormalize_action"))
        }

    def normalize_action(self, action: torch.Tensor, clip: bool = True) -> torch.Tensor:
        """Env-unit actions [..., 7] -> the normalised space of NORMALIZED_CHUNK_KEY (BC targets);
        ``clip=False`` keeps actions beyond the statistics' q01/q99 beyond [-1, 1]."""
        return self.stage("unnormalize_action").normalize(action, clip)

    # -- fine-tuning ------------------------------------------------------------------------
    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Every parameter in exactly one named group: the backbone's groups plus
        ``proprio_projector``, ``health_projector`` (if used), ``action_head`` and
        ``health_residual`` (if used)."""
        groups = dict(self.stage("backbone").parameter_groups())
        for name in ("proprio_projector", "health_projector", "action_head", "health_residual"):
            if name in self.module:
                groups[name] = list(self.stage(name).parameters())
        return groups

    def set_trainable(self, groups: Sequence[str] = PAPER_TRAINABLE_GROUPS) -> tuple[list[str], int]:
        """Freeze all parameters except those of ``groups``; return (trainable names, count).

        Frozen modules still pass gradients, so action queries train through the frozen backbone.
        """
        available = self.parameter_groups()
        unknown = sorted(set(groups) - set(available))
        if unknown:
            raise ValueError(f"unknown parameter group(s) {unknown}; available: {sorted(available)}")
        trainable = {id(p) for name in groups for p in available[name]}
        names = []
        for name, parameter in self.named_parameters():
            parameter.requires_grad_(id(parameter) in trainable)
            if parameter.requires_grad:
                names.append(name)
        count = sum(p.numel() for p in self.parameters() if p.requires_grad)
        return names, count

    # -- checkpoints ------------------------------------------------------------------------
    def save_pretrained(self, directory: str | os.PathLike) -> None:
        """Write the weights (normalisation statistics included) and ``config.json`` to ``directory``
        (atomically, named by their digest: see :func:`write_pretrained`)."""
        write_pretrained(directory, self.state_dict(), _config_relative_to(self.config.to_dict(), Path(directory)))

    @classmethod
    def from_pretrained(
        cls,
        directory: str | os.PathLike,
        weights_digest: str | None = None,
        device: str | torch.device = "cpu",
        health_key: NestedKey = HEALTH_KEY,
    ) -> "HealthConditionedVLA":
        """Load a ``save_pretrained`` checkpoint, in eval mode, on ``device`` (checkpoints hold CPU tensors,
        whatever device saved them).

        The weights' SHA-256 is checked against the one ``config.json`` records (a corrupt file
        raises ValueError naming it); ``weights_digest`` (see :func:`weights_digest`) also demands
        those exact weights. A save running meanwhile is waited for. Mismatches raise ValueError
        naming them. ``health_key``: see ``__init__``.
        """
        manifest, tensors, _ = read_checkpoint(directory, weights_digest)
        model = cls(HealthVLAConfig.from_dict(_config_resolved_in(manifest["config"], Path(directory))), health_key)
        model.load_checked_state_dict(tensors, source=str(Path(directory) / manifest["weights_file"]))
        return model.to(device).eval()

    @classmethod
    def from_base(cls, base_directory: str | os.PathLike, **overrides: Any) -> "HealthConditionedVLA":
        """A health-conditioned model initialised from a health-blind base checkpoint, in eval mode.

        Every base weight (and its normalisation statistics) is copied; the new Health Projector
        (and ``HealthResidual``, with ``health_residual=True``) starts at zero, so the result
        predicts exactly what the base does. Like ``from_pretrained`` it is in eval mode; only
        the new parts (``health_projector``, ``health_residual``) are trainable (``set_trainable``
        or ``hvla.trainers.train(trainable=...)`` choose others). ``overrides`` change fields of
        the config (e.g. ``health_hidden_dim``, ``image_crop_area``).
        """
        base = cls.from_pretrained(base_directory)
        if base.config.use_health:
            raise ValueError(f"{base_directory} is already health-conditioned; load it with from_pretrained")
        config = HealthVLAConfig.from_dict({**base.config.to_dict(), **overrides, "use_health": True})
        model = cls(config)
        new_stages = [name for name in ("health_projector", "health_residual") if name in model.module]
        fresh = {k: v for k, v in model.state_dict().items() if k.startswith(tuple(f"module.{n}." for n in new_stages))}
        model.load_checked_state_dict({**base.state_dict(), **fresh}, source=str(base_directory))
        model.set_trainable(new_stages)
        return model.eval()

    def load_checked_state_dict(self, tensors: Mapping[str, torch.Tensor], source: str = "checkpoint") -> None:
        """``load_state_dict`` that first lists every missing, unexpected and mis-shaped entry."""
        expected = self.state_dict()
        missing = sorted(set(expected) - set(tensors))
        unexpected = sorted(set(tensors) - set(expected))
        mismatched = {
            name: (tuple(tensors[name].shape), tuple(value.shape))
            for name, value in expected.items()
            if name in tensors and tensors[name].shape != value.shape
        }
        problems = []
        if missing:
            problems.append(f"missing keys {preview(missing)}")
        if unexpected:
            problems.append(f"unexpected keys {preview(unexpected)}")
        if mismatched:
            shapes = [f"{name}: checkpoint {got} vs model {want}" for name, (got, want) in mismatched.items()]
            problems.append(f"shape mismatch {preview(shapes)}")
        if problems:
            raise ValueError(f"{source} does not match the model its config describes: " + "; ".join(problems))
        self.load_state_dict(tensors)


def preview(items: list[str], limit: int = 5) -> str:
    """The first ``limit`` of ``items`` for an error message, with their count when there are more."""
    shown = ", ".join(items[:limit])
    return f"[{shown}{f', ... ({len(items)} in all)' if len(items) > limit else ''}]"


def _config_relative_to(config: dict[str, Any], directory: Path) -> dict[str, Any]:
    """``config`` as saved in ``directory``: a backbone LLM stored inside the checkpoint is named relative
    to it, so the directory can be moved or copied whole."""
    llm_path = config["backbone"].get("llm_path")
    if llm_path is not None and Path(llm_path).resolve().is_relative_to(directory.resolve()):
        relative = Path(llm_path).resolve().relative_to(directory.resolve())
        config = {**config, "backbone": {**config["backbone"], "llm_path": str(relative)}}
    return config


def _config_resolved_in(config: dict[str, Any], directory: Path) -> dict[str, Any]:
    """``config`` read from ``directory``: a relative backbone LLM path is relative to that directory."""
    llm_path = config.get("backbone", {}).get("llm_path") if isinstance(config, dict) else None
    if isinstance(llm_path, str) and not Path(llm_path).is_absolute():
        config = {**config, "backbone": {**config["backbone"], "llm_path": str((directory / llm_path).resolve())}}
    return config


def weights_digest(directory: str | os.PathLike) -> str:
    """The first 12 hex digits of the SHA-256 of a ``save_pretrained`` directory's weights (recorded
    in its ``config.json``; hashed from the file for checkpoints saved before it was recorded)."""
    directory = Path(directory)
    manifest = _read_manifest(directory)
    if "weights_sha256" in manifest:
        return str(manifest["weights_sha256"])[:DIGEST_LENGTH]
    return file_digest(_weights_path(manifest, directory))[:DIGEST_LENGTH]


def write_pretrained(directory: str | os.PathLike, state_dict: Mapping[str, torch.Tensor], config: dict[str, Any]) -> None:
    """Write a module's weights and ``config.json`` (its ``config`` as JSON) to ``directory``: the format
    of every ``save_pretrained`` here (the policy's, the health estimator's).

    Atomic, and safe beside concurrent readers: the weights go to a temp sibling, are flushed
    to disk and renamed to ``model-<digest>.safetensors`` (the first 12 hex digits of their
    SHA-256), then ``config.json``, which names that file and records its SHA-256, replaces
    the old one the same way.
    A reader sees the old checkpoint or the new one whole; an interrupted save leaves the
    previous one loadable. Weight files no longer named are removed last. Files get the
    usual mode (0666 less the umask). The same weights always give the same files.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    data = save({name: value.detach().cpu().contiguous() for name, value in state_dict.items()})
    digest = hashlib.sha256(data).hexdigest()
    weights_file = f"model-{digest[:DIGEST_LENGTH]}.safetensors"
    write_atomically(directory / weights_file, data)
    manifest = {"format_version": FORMAT_VERSION, "weights_file": weights_file, "weights_sha256": digest, "config": config}
    write_atomically(directory / CONFIG_FILE, json.dumps(manifest, indent=2).encode())
    for stale in directory.glob("model-*.safetensors"):
        if stale.name != weights_file:
            stale.unlink(missing_ok=True)


def read_checkpoint(
    directory: str | os.PathLike, weights_digest: str | None = None
) -> tuple[dict[str, Any], dict[str, torch.Tensor], str]:
    """The manifest (``config.json``), the verified weights and their digest (as :func:`weights_digest`)
    of a ``save_pretrained`` directory; ``weights_digest`` demands those exact weights (ValueError otherwise).

    The weights are read once, hashed and parsed from the same bytes, so what loads is what was
    checked (checkpoints saved before ``config.json`` recorded the SHA-256 load unchecked). When
    the named file vanishes because a concurrent save replaced it, the new manifest is read and
    loaded instead (a few tries).
    """
    directory = Path(directory)
    for _ in range(_LOAD_ATTEMPTS):
        manifest = _read_manifest(directory)
        weights_path = _weights_path(manifest, directory)
        try:
            data = weights_path.read_bytes()
        except FileNotFoundError:
            if _read_manifest(directory)["weights_file"] != manifest["weights_file"]:
                continue  # a save published other weights meanwhile
            raise FileNotFoundError(f"{directory / CONFIG_FILE} names weights {weights_path.name}, which do not exist") from None
        digest = hashlib.sha256(data).hexdigest()
        if manifest.get("weights_sha256", digest) != digest:
            raise ValueError(
                f"{weights_path} is corrupt: its SHA-256 is {digest}, {CONFIG_FILE} records "
                f"{manifest['weights_sha256']}; save or copy the checkpoint again"
            )
        if weights_digest is not None and digest[:DIGEST_LENGTH] != weights_digest:
            raise ValueError(
                f"{directory} now holds other weights ({manifest['weights_file']}) than {weights_digest}: "
                "it was re-saved since it was chosen"
            )
        return manifest, load(data), digest[:DIGEST_LENGTH]
    raise RuntimeError(f"{directory} was re-saved {_LOAD_ATTEMPTS} times while loading it; load it once the saves stop")


def _read_manifest(directory: Path) -> dict[str, Any]:
    path = directory / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no {CONFIG_FILE} in {directory} (not a save_pretrained directory)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from err
    if not isinstance(manifest, dict) or manifest.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: expected format_version {FORMAT_VERSION}")
    if not isinstance(manifest.get("config"), dict):
        raise ValueError(f"{path} holds no model config")
    return manifest


def _weights_path(manifest: dict[str, Any], directory: Path) -> Path:
    name = manifest.get("weights_file")
    if not isinstance(name, str) or Path(name).name != name or not name.endswith(".safetensors"):
        raise ValueError(f"{directory / CONFIG_FILE}: weights_file {name!r} is not a .safetensors file name in {directory}")
    return directory / name
