"""Upstream VLA-Adapter checkpoints (OpenHelix-Team/VLA-Adapter, built on prismatic/OpenVLA) -> ``HealthConditionedVLA``.

An upstream checkpoint directory (e.g. the released LIBERO-Spatial-Pro) holds:

- ``config.json``: prismatic's ``OpenVLAConfig`` (``use_fused_vision_backbone``, ``timm_model_ids``,
  ``image_sizes``, ``timm_override_act_layers``, ``text_config`` = the Qwen2 LLM's config);
- ``model.safetensors`` (or the shards ``model.safetensors.index.json`` names): the VLM;
- ``action_head--<step>_checkpoint.pt`` and ``proprio_projector--<step>_checkpoint.pt``: torch
  state dicts, their keys possibly prefixed ``module.`` (DDP);
- ``dataset_statistics.json``: per dataset, q01/q99 of ``action`` and ``proprio`` (and a mask of
  the normalised action dims);
- the tokenizer's files.

Every upstream key is used or refused by name; any other key stops the conversion, named:

=========================================================  =================================================
upstream key                                               hvla key (``module.<stage>.module.`` left out)
=========================================================  =================================================
``vision_backbone.featurizer.*`` (DINOv2)                  ``backbone.vision.featurizer.*`` [1]
``vision_backbone.fused_featurizer.*`` (SigLIP)            ``backbone.vision.fused_featurizer.*`` [1]
``projector.fc1`` / ``fc2`` / ``fc3``                      ``backbone.vision_projector.fc1`` / ``fc2`` / ``fc3``
``language_model.model.*`` (Qwen2)                         ``backbone.language_model.*``
``action_queries.weight``                                  ``backbone.action_queries.weight``
head ``model.layer_norm1`` / ``model.fc1``                 ``action_head.stem_norm`` / ``stem_proj``
head ``model.mlp_resnet_blocks.<i>.*``                     ``action_head.blocks.<i>.*``
head ``model.layer_norm2`` / ``model.fc2``                 ``action_head.out_norm`` / ``out_proj``
proprio ``fc1`` / ``fc2``                                  ``proprio_projector.fc1`` / ``fc2``
=========================================================  =================================================

[1] LayerScale's ``scale_factor`` (upstream's Hugging Face rename) is timm's ``gamma``.

Refused, because upstream's own forward pass does not read them either: each ViT's last block,
final norm and pooling head (upstream's features are the second-to-last block's output),
``language_model.lm_head`` (the head reads hidden states, not logits) and each head block's
``film_gen`` (a FiLM layer upstream keeps only so that its checkpoints load). New in the
converted model: the Health Projector (zero-initialised, so the model predicts exactly what
upstream's does) and the normalisation statistics (from ``dataset_statistics.json``).

The converted directory is a ``save_pretrained`` checkpoint plus ``language_model/`` (the Qwen2
config, weights and tokenizer, which the backbone's ``llm_path`` names) and ``conversion.json``
(every upstream key and what became of it). Upstream's conventions become configuration: its
prompt (``Qwen2BackboneConfig.vla_adapter``) and its gripper (1 open, 0 close, executed as its
sign: ``gripper_open_close=(1, 0)``, ``binarize_gripper``).
"""

import json
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from hvla.io import write_atomically
from hvla.modules.configs import ActionHeadConfig, HealthVLAConfig, Qwen2BackboneConfig
from hvla.modules.normalization import ACTION_STATS_KEY, STATE_STATS_KEY
from hvla.modules.policy import HealthConditionedVLA, preview

#: Upstream's component files, by the name its loader looks for in the file name.
VLM_FILE = "model.safetensors"
VLM_INDEX_FILE = "model.safetensors.index.json"
ACTION_HEAD_PATTERN = "action_head"
PROPRIO_PROJECTOR_PATTERN = "proprio_projector"
STATISTICS_FILE = "dataset_statistics.json"
#: Where the converted checkpoint keeps its Qwen2 LLM and tokenizer, and its key report.
LANGUAGE_MODEL_DIR = "language_model"
REPORT_FILE = "conversion.json"
#: Upstream's chunk length on LIBERO (its NUM_ACTIONS_CHUNK; not recorded in its checkpoints).
UPSTREAM_CHUNK_SIZE = 8
#: hvla stages whose weights upstream does not have: started fresh or set from the statistics.
_NEW_STAGES = ("health_projector", "normalize_state", "unnormalize_action")


def _stage_key(stage: str, rest: str) -> str:
    return f"module.{stage}.module.{rest}"


@dataclass(frozen=True)
class Refused:
    """An upstream key left out of the converted model, and why."""

    reason: str


_VIT_LAST_BLOCK = Refused("the ViT's last block: upstream's features are the second-to-last block's output")
_VIT_TOP = Refused("the ViT's final norm / pooling head: upstream's features are the second-to-last block's output")
_LM_HEAD = Refused("the LLM's output layer: the action head reads hidden states, never logits")
_FILM = Refused("upstream's unused FiLM layer, kept there only so that its checkpoints load")


def _vlm_key(key: str, kept_blocks: Mapping[str, int]) -> str | Refused | None:
    """The hvla key of a VLM key, a refusal, or None for a key this converter does not know."""
    if match := re.fullmatch(r"vision_backbone\.(featurizer|fused_featurizer)\.(.+)", key):
        vit, rest = match.groups()
        block = re.match(r"blocks\.(\d+)\.", rest)
        if block and int(block[1]) >= kept_blocks[vit]:
            return _VIT_LAST_BLOCK
        if rest.split(".")[0] in ("norm", "fc_norm", "attn_pool", "head"):
            return _VIT_TOP
        return _stage_key("backbone", f"vision.{vit}.{re.sub(r'\.scale_factor$', '.gamma', rest)}")
    if match := re.fullmatch(r"projector\.(fc[123]\.(weight|bias))", key):
        return _stage_key("backbone", f"vision_projector.{match[1]}")
    if key.startswith("language_model.model."):
        return _stage_key("backbone", "language_model." + key.removeprefix("language_model.model."))
    if key == "language_model.lm_head.weight":
        return _LM_HEAD
    if key == "action_queries.weight":
        return _stage_key("backbone", key)
    return None


#: The parameterised layers of upstream's ``MLPResNetBlock_Pro`` (hvla's ``BridgeAttentionBlock`` names them alike).
_PRO_BLOCK_LAYERS = "q_proj|k_self|v_self|k_adapter|v_adapter|k_task|v_task|o_proj|ffn\\.[01]"
_HEAD_NAMES = {"layer_norm1": "stem_norm", "fc1": "stem_proj", "layer_norm2": "out_norm", "fc2": "out_proj"}


def _action_head_key(key: str) -> str | Refused | None:
    if re.fullmatch(r"model\.mlp_resnet_blocks\.\d+\.film_gen\..+", key):
        return _FILM
    if match := re.fullmatch(
        rf"model\.mlp_resnet_blocks\.(\d+\.(?:(?:{_PRO_BLOCK_LAYERS})\.(?:weight|bias)|gating_factor))", key
    ):
        return _stage_key("action_head", f"blocks.{match[1]}")
    if (match := re.fullmatch(r"model\.(\w+)\.(weight|bias)", key)) and match[1] in _HEAD_NAMES:
        return _stage_key("action_head", f"{_HEAD_NAMES[match[1]]}.{match[2]}")
    return None


def _proprio_projector_key(key: str) -> str | Refused | None:
    return _stage_key("proprio_projector", key) if re.fullmatch(r"fc[12]\.(weight|bias)", key) else None


@dataclass
class UpstreamCheckpoint:
    """An upstream checkpoint directory, read: its config, its tensors per file and its dataset statistics."""

    directory: Path
    config: dict[str, Any]
    #: File name -> tensors (the VLM's shards under ``VLM_FILE``), ``module.`` prefixes removed.
    files: dict[str, dict[str, torch.Tensor]]
    statistics: dict[str, Any]
    #: Upstream file name -> which component it holds ("vlm", "action_head", "proprio_projector").
    components: dict[str, str]

    def tensors(self, component: str) -> dict[str, torch.Tensor]:
        """The tensors of ``component`` ("vlm", "action_head" or "proprio_projector")."""
        return next(self.files[name] for name, kind in self.components.items() if kind == component)

    @classmethod
    def read(cls, directory: str | os.PathLike) -> "UpstreamCheckpoint":
        """Read ``directory``; a missing or ambiguous file raises naming it."""
        directory = Path(directory)
        if not directory.is_dir():
            raise FileNotFoundError(f"upstream checkpoint directory {directory} does not exist")
        config = _read_json(directory / "config.json")
        statistics = _read_json(directory / STATISTICS_FILE)
        files = {VLM_FILE: _read_vlm(directory)}
        components = {VLM_FILE: "vlm"}
        for pattern in (ACTION_HEAD_PATTERN, PROPRIO_PROJECTOR_PATTERN):
            path = _component_file(directory, pattern)
            state = torch.load(path, map_location="cpu", weights_only=True)
            files[path.name] = {key.removeprefix("module."): value for key, value in state.items()}
            components[path.name] = pattern
        return cls(directory, config, files, statistics, components)


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise FileNotFoundError(f"no {path.name} in {path.parent} (an upstream VLA-Adapter checkpoint has one)")
    data = json.loads(path.read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return data


def _read_vlm(directory: Path) -> dict[str, torch.Tensor]:
    index = directory / VLM_INDEX_FILE
    if index.is_file():
        shards = sorted(set(_read_json(index)["weight_map"].values()))
    elif (directory / VLM_FILE).is_file():
        shards = [VLM_FILE]
    else:
        raise FileNotFoundError(f"no {VLM_FILE} or {VLM_INDEX_FILE} in {directory}")
    tensors: dict[str, torch.Tensor] = {}
    for shard in shards:
        tensors.update(load_file(directory / shard))
    return tensors


def _component_file(directory: Path, pattern: str) -> Path:
    """The one ``*<pattern>*checkpoint*`` file, as upstream's loader finds it."""
    matches = sorted(p for p in directory.iterdir() if pattern in p.name and "checkpoint" in p.name)
    if len(matches) != 1:
        raise FileNotFoundError(
            f"expected exactly one {pattern}--*checkpoint.pt file in {directory}, found {[p.name for p in matches]}"
        )
    return matches[0]


@dataclass
class ConversionReport:
    """What became of every upstream key, per upstream file; and the hvla entries that are new."""

    source: str
    used: dict[str, dict[str, str]]
    refused: dict[str, dict[str, str]]
    new: dict[str, str]

    def summary(self) -> str:
        used, refused = (sum(map(len, keys.values())) for keys in (self.used, self.refused))
        return f"{used} upstream tensors used, {refused} refused by name (see {REPORT_FILE}), {len(self.new)} new hvla entries"


def map_upstream_keys(upstream: UpstreamCheckpoint) -> tuple[dict[tuple[str, str], str], ConversionReport]:
    """``{(file, upstream key): hvla key}`` and the report; unknown keys raise ValueError naming them."""
    vlm = upstream.tensors("vlm")
    kept_blocks = {}
    for vit in ("featurizer", "fused_featurizer"):
        blocks = {int(m[1]) for key in vlm if (m := re.match(rf"vision_backbone\.{vit}\.blocks\.(\d+)\.", key))}
        if not blocks:
            raise ValueError(f"{VLM_FILE} has no vision_backbone.{vit}.blocks.* (not a fused DINOv2 + SigLIP checkpoint)")
        kept_blocks[vit] = max(blocks)  # upstream reads block depth - 2, i.e. keeps blocks 0..depth - 2
    rules: dict[str, Callable[[str], str | Refused | None]] = {
        "vlm": lambda key: _vlm_key(key, kept_blocks),
        ACTION_HEAD_PATTERN: _action_head_key,
        PROPRIO_PROJECTOR_PATTERN: _proprio_projector_key,
    }
    mapping: dict[tuple[str, str], str] = {}
    used: dict[str, dict[str, str]] = {}
    refused: dict[str, dict[str, str]] = {}
    unknown: list[str] = []
    for name, component in upstream.components.items():
        for key in sorted(upstream.files[name]):
            target = rules[component](key)
            if target is None:
                unknown.append(f"{name}: {key}")
            elif isinstance(target, Refused):
                refused.setdefault(name, {})[key] = target.reason
            else:
                mapping[(name, key)] = target
                used.setdefault(name, {})[key] = target
    if unknown:
        hint = ""
        if any(re.search(r"mlp_resnet_blocks\.\d+\.[kv]_proj\.", key) for key in unknown):
            hint = " (shared k_proj / v_proj: upstream's non-Pro head; hvla implements the Pro head only)"
        raise ValueError(f"{upstream.directory}: unknown upstream keys {preview(unknown)}{hint}")
    return mapping, ConversionReport(str(upstream.directory), used, refused, {})


def _dataset_statistics(upstream: UpstreamCheckpoint, unnorm_key: str | None) -> dict[str, Any]:
    available = sorted(upstream.statistics)
    if unnorm_key is None:
        if len(available) != 1:
            raise ValueError(f"{STATISTICS_FILE} has statistics of {available}: choose one with unnorm_key")
        unnorm_key = available[0]
    if unnorm_key not in upstream.statistics:
        raise ValueError(f"unnorm_key {unnorm_key!r} is not in {STATISTICS_FILE}; it has {available}")
    entry = upstream.statistics[unnorm_key]
    for feature in ("action", "proprio"):
        missing = [s for s in ("q01", "q99") if s not in entry.get(feature, {})]
        if missing:
            raise ValueError(f"{STATISTICS_FILE}[{unnorm_key!r}][{feature!r}] lacks {missing}")
    if not all(entry["proprio"].get("mask", [True])):
        raise ValueError(f"{STATISTICS_FILE}[{unnorm_key!r}]: proprio has unnormalised dims; hvla normalises every state dim")
    return entry


def vla_adapter_config(
    upstream: UpstreamCheckpoint,
    llm_path: str,
    statistics: Mapping[str, Any],
    use_health: bool = True,
    chunk_size: int = UPSTREAM_CHUNK_SIZE,
    vit_overrides: Mapping[str, int] | None = None,
) -> HealthVLAConfig:
    """The ``HealthVLAConfig`` of an upstream checkpoint: its widths from its config and tensor shapes,
    its prompt and gripper conventions, its augmentation (crop area 0.9, colour jitter)."""
    config = upstream.config
    if config.get("use_fused_vision_backbone") is not True:
        raise ValueError("config.json: use_fused_vision_backbone must be true (the fused DINOv2 + SigLIP encoder)")
    timm_models, image_sizes = config.get("timm_model_ids"), config.get("image_sizes")
    if not (
        isinstance(timm_models, list) and len(timm_models) == 2 and isinstance(image_sizes, list) and len(set(image_sizes)) == 1
    ):
        raise ValueError(f"config.json: expected 2 timm_model_ids and 2 equal image_sizes, got {timm_models} / {image_sizes}")
    if any(layer is not None for layer in config.get("timm_override_act_layers", [])):
        raise ValueError(f"config.json: timm_override_act_layers {config['timm_override_act_layers']} are not supported")
    text = config.get("text_config", {})
    if text.get("model_type") != "qwen2":
        raise ValueError(f"config.json: text_config must describe a qwen2 LLM, got model_type {text.get('model_type')!r}")
    vlm, head = upstream.tensors("vlm"), upstream.tensors(ACTION_HEAD_PATTERN)
    backbone = Qwen2BackboneConfig.vla_adapter(
        llm_path,
        image_size=image_sizes[0],
        patch_size=vlm["vision_backbone.featurizer.patch_embed.proj.weight"].shape[-1],
        vision_width=vlm["projector.fc1.weight"].shape[1],
        timm_models=tuple(timm_models),
        vit_overrides=dict(vit_overrides or {}),
        num_action_queries=vlm["action_queries.weight"].shape[0],
    )
    width = text["hidden_size"]
    mask = statistics["action"].get("mask", [True] * len(statistics["action"]["q01"]))
    return HealthVLAConfig(
        backbone=backbone,
        head=ActionHeadConfig(
            width=width, num_blocks=text["num_hidden_layers"], chunk_size=chunk_size, action_dim=head["model.fc2.weight"].shape[0]
        ),
        use_health=use_health,
        health_hidden_dim=width,
        state_dim=upstream.tensors(PROPRIO_PROJECTOR_PATTERN)["fc1.weight"].shape[1],
        unnormalized_action_dims=tuple(i for i, normalized in enumerate(mask) if not normalized),
        gripper_open_close=(1.0, 0.0),
        binarize_gripper=True,
        image_crop_area=0.9,
        color_jitter=True,
    )


def _write_language_model(upstream: UpstreamCheckpoint, directory: Path) -> None:
    """``directory`` as a ``transformers`` Qwen2 checkpoint: upstream's LLM config, weights and tokenizer."""
    from transformers import AutoTokenizer

    directory.mkdir(parents=True, exist_ok=True)
    write_atomically(directory / "config.json", json.dumps(upstream.config["text_config"], indent=2).encode())
    prefix = "language_model."
    weights = {
        key.removeprefix(prefix): value.contiguous()
        for key, value in upstream.tensors("vlm").items()
        if key.startswith(prefix + "model.")
    }
    save_file(weights, directory / "model.safetensors")
    AutoTokenizer.from_pretrained(upstream.directory, local_files_only=True).save_pretrained(directory)


def convert_vla_adapter(
    source: str | os.PathLike,
    destination: str | os.PathLike,
    unnorm_key: str | None = None,
    use_health: bool = True,
    chunk_size: int = UPSTREAM_CHUNK_SIZE,
    vit_overrides: Mapping[str, int] | None = None,
) -> ConversionReport:
    """Convert the upstream checkpoint in ``source`` into a ``HealthConditionedVLA`` checkpoint in ``destination``.

    Unknown keys, a missing file or statistics entry stop it before anything is written; a
    tensor that fits no hvla entry (name or shape) and an hvla entry upstream lacks stop it
    before the checkpoint is saved. Load the result with ``HealthConditionedVLA.from_pretrained``.
    """
    upstream = UpstreamCheckpoint.read(source)
    mapping, report = map_upstream_keys(upstream)
    statistics = _dataset_statistics(upstream, unnorm_key)
    destination = Path(destination)
    llm_path = (destination / LANGUAGE_MODEL_DIR).resolve()
    config = vla_adapter_config(upstream, str(llm_path), statistics, use_health, chunk_size, vit_overrides)
    _write_language_model(upstream, llm_path)
    model = HealthConditionedVLA(config)
    expected = model.state_dict()
    converted, problems = {}, []
    for (name, key), target in mapping.items():
        value = upstream.files[name][key]
        if target not in expected:
            problems.append(f"{name}: {key} has no hvla entry {target}")
        elif value.shape != expected[target].shape:
            problems.append(f"{name}: {key} {tuple(value.shape)} does not fit {target} {tuple(expected[target].shape)}")
        else:
            converted[target] = value.to(expected[target].dtype)
    new_prefixes = tuple(_stage_key(stage, "") for stage in _NEW_STAGES)
    missing = sorted(k for k in expected if k not in converted and not k.startswith(new_prefixes))
    if missing:
        problems.append(f"entries the upstream checkpoint lacks: {preview(missing)}")
    if problems:
        raise ValueError(f"{source} does not fit the model its config describes: {preview(problems)}")
    model.load_checked_state_dict({**expected, **converted}, source=str(source))
    model.set_normalization_stats({STATE_STATS_KEY: statistics["proprio"], ACTION_STATS_KEY: statistics["action"]})
    model.save_pretrained(destination)
    report.new = {
        key: "zero-initialised (new)" if key.startswith(new_prefixes[0]) else f"{STATISTICS_FILE} q01/q99"
        for key in expected
        if key.startswith(new_prefixes)
    }
    write_atomically(destination / REPORT_FILE, json.dumps(asdict(report), indent=2).encode())
    return report
