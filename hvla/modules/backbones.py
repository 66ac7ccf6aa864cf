"""Vision-language backbones: two camera images + instruction -> per-layer head features.

Both backbones share one interface, which is all the action head and the policy rely on:

- ``forward(agentview, wrist, instruction) -> (task_features, action_query_features)``, with
  images uint8 [..., 3, H, W] (float in [0, 1] also accepted) and the instruction a ``str``
  or a (nested) list of ``str`` matching the batch; outputs [..., L, Kt, d] (vision positions)
  and [..., L, Q, d] (the Q = 64 action-query positions), index i = output of layer i+1;
- attributes ``width`` (d) and ``num_layers`` (L);
- ``parameter_groups()``: ``{"vision", "language_model", "action_queries"}`` -> parameters.

The sequence is [vision tokens of both cameras ; instruction tokens ; action queries]: the
queries take the place of VLA-Adapter's 64 placeholder tokens at the end of the LLM input.
"""

import re
import warnings
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from hvla.keys import CAMERAS
from hvla.modules.configs import BackboneConfig, CompactBackboneConfig, Qwen2BackboneConfig
from hvla.modules.projectors import VisionProjector

#: A word: a run of Unicode letters and digits.
_WORD = re.compile(r"[^\W_]+")
#: How far a float image may stray outside [0, 1] (round-off of the crop's resampling).
_FLOAT_IMAGE_SLACK = 1e-3


def instruction_strings(instruction: Any, count: int) -> list[str]:
    """``count`` instruction strings from a str (shared by the batch) or a nested list of str."""
    if isinstance(instruction, str):
        return [instruction] * count
    flat: list[Any] = []
    pending = [instruction]
    while pending:
        item = pending.pop()
        if isinstance(item, (list, tuple)):
            pending.extend(reversed(item))
        else:
            flat.append(item)
    if len(flat) != count or not all(isinstance(s, str) for s in flat):
        raise ValueError(f"instruction must be a str or {count} str (one per batch element), got {instruction!r}")
    return flat


def _flatten_batch(images: torch.Tensor) -> torch.Tensor:
    return images.reshape(-1, *images.shape[-3:])


def unit_pixels(image: torch.Tensor, name: str, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """Camera ``name``'s image as ``dtype`` values in [0, 1] on ``device``: uint8 / 255, or a float image
    already in [0, 1] (one outside it, e.g. 0..255, raises ValueError)."""
    pixels = image.to(device)
    if pixels.dtype == torch.uint8:
        return pixels.to(dtype) / 255
    pixels = pixels.to(dtype)
    low, high = pixels.aminmax()
    if not (low >= -_FLOAT_IMAGE_SLACK and high <= 1 + _FLOAT_IMAGE_SLACK):  # False for NaN too
        raise ValueError(
            f"{name} image: float images must lie in [0, 1] (uint8 for 0..255), got values in [{float(low):g}, {float(high):g}]"
        )
    return pixels


class PatchEncoder(nn.Module):
    """ViT-style patch embedding shared by the cameras, with per-camera and per-patch embeddings.

    Images are scaled to [-1, 1] (uint8 / 255, or float in [0, 1]: a float image outside it,
    e.g. 0..255, raises ValueError); output [N, cameras * patches, width] in ``CAMERAS`` order.
    """

    def __init__(self, image_size: int, patch_size: int, width: int) -> None:
        super().__init__()
        self.image_size = image_size
        self.width = width
        self.proj = nn.Conv2d(3, width, kernel_size=patch_size, stride=patch_size)
        self.patch_position = nn.Parameter(0.02 * torch.randn((image_size // patch_size) ** 2, width))
        self.camera_embedding = nn.Parameter(0.02 * torch.randn(len(CAMERAS), 1, width))

    def forward(self, images: Sequence[torch.Tensor]) -> torch.Tensor:
        tokens = []
        for camera, (name, image) in enumerate(zip(CAMERAS, images, strict=True)):
            if image.shape[-3:] != (3, self.image_size, self.image_size):
                raise ValueError(
                    f"{name} image must be [..., 3, {self.image_size}, {self.image_size}], got {tuple(image.shape)}"
                )
            pixels = unit_pixels(image, name, self.proj.weight.device, self.proj.weight.dtype)
            patches = self.proj(2 * pixels - 1).flatten(2).transpose(1, 2)
            tokens.append(patches + self.patch_position + self.camera_embedding[camera])
        return torch.cat(tokens, dim=1)


class HashingTokenizer:
    """Lower-cased words -> ids 1..vocab_size-1 by CRC32 of their UTF-8 bytes, padded with 0 to
    exactly ``max_tokens``.

    A word is a run of Unicode letters and digits, so any script tokenizes (ASCII text splits as
    ``[a-z0-9]+`` does). Needs no vocabulary or download, is deterministic across processes
    (unlike ``hash``) and defined for unseen words; distinct words may collide, rarely at 4096
    buckets. The fixed length makes every element's sequence independent of its batch, with no
    attention mask. Words past ``max_tokens`` are dropped, with a warning once per instruction.
    """

    def __init__(self, vocab_size: int, max_tokens: int) -> None:
        self.vocab_size = vocab_size
        self.max_tokens = max_tokens
        self._truncated: set[str] = set()

    def __call__(self, texts: Sequence[str], device: torch.device) -> torch.Tensor:
        """Token ids [len(texts), max_tokens]; longer texts are truncated (see the class docstring)."""
        ids = torch.zeros(len(texts), self.max_tokens, dtype=torch.long)
        for index, text in enumerate(texts):
            words = _WORD.findall(text.lower())
            if len(words) > self.max_tokens and text not in self._truncated:
                self._truncated.add(text)
                warnings.warn(
                    f"instruction {text!r} has {len(words)} words; the backbone reads the first "
                    f"{self.max_tokens} (max_instruction_tokens)",
                    stacklevel=2,
                )
            words = words[: self.max_tokens]
            ids[index, : len(words)] = torch.tensor(
                [1 + zlib.crc32(word.encode()) % (self.vocab_size - 1) for word in words], dtype=torch.long
            )
        return ids.to(device)


def _split_layers(
    layer_states: Sequence[torch.Tensor], task_positions: slice, num_queries: int, batch_shape: torch.Size
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-layer [N, S, d] states -> task (the vision positions) / action-query (the last ones) features [*batch, L, K, d]."""
    states = torch.stack(tuple(layer_states), dim=1)
    task = states[:, :, task_positions]
    queries = states[:, :, -num_queries:]
    return task.reshape(*batch_shape, *task.shape[1:]), queries.reshape(*batch_shape, *queries.shape[1:])


class CompactVLBackbone(nn.Module):
    """Default backbone: patch encoder + hashed instruction words + 64 action queries + L pre-norm
    bidirectional transformer layers. Small enough to train from scratch on CPU.
    """

    def __init__(self, config: CompactBackboneConfig) -> None:
        super().__init__()
        self.config = config
        self.width = config.width
        self.num_layers = config.num_layers
        self.vision = PatchEncoder(config.image_size, config.patch_size, config.width)
        self.tokenizer = HashingTokenizer(config.vocab_size, config.max_instruction_tokens)
        self.word_embedding = nn.Embedding(config.vocab_size, config.width, padding_idx=0)
        self.word_position = nn.Parameter(0.02 * torch.randn(config.max_instruction_tokens, config.width))
        self.action_queries = nn.Embedding(config.num_action_queries, config.width)
        nn.init.normal_(self.action_queries.weight, std=0.02)
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                config.width,
                config.num_heads,
                config.mlp_ratio * config.width,
                dropout=0.0,
                activation="gelu",
                batch_first=True,
                norm_first=True,
            )
            for _ in range(config.num_layers)
        )

    def forward(
        self, agentview: torch.Tensor, wrist: torch.Tensor, instruction: Any
    ) -> tuple[torch.Tensor, torch.Tensor]:
        batch_shape = agentview.shape[:-3]
        vision = self.vision([_flatten_batch(agentview), _flatten_batch(wrist)])
        count = vision.shape[0]
        ids = self.tokenizer(instruction_strings(instruction, count), vision.device)
        words = self.word_embedding(ids) + self.word_position
        queries = self.action_queries.weight.expand(count, -1, -1)
        x = torch.cat([vision, words, queries], dim=1)
        layer_states = []
        for layer in self.layers:
            x = layer(x)
            layer_states.append(x)
        return _split_layers(layer_states, slice(0, vision.shape[1]), queries.shape[1], batch_shape)

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        return {
            "vision": list(self.vision.parameters()),
            "language_model": [self.word_embedding.weight, self.word_position, *self.layers.parameters()],
            "action_queries": [self.action_queries.weight],
        }


class Qwen2VLABackbone(nn.Module):
    """VLA-Adapter-style backbone around a Qwen2 LLM loaded from ``config.llm_path`` (local only).

    LLM input: [the prompt's first ``prompt_tokens_before_vision`` tokens ; projected vision
    patches ; the rest of the prompt (right-padded, masked) ; 64 action queries]; position ids
    skip padding, so an element's features do not depend on what it is batched with. Causal
    attention (the LLM's own). The per-layer features are the LLM's hidden states 1..L (the last
    one after the final norm, as ``transformers`` returns them).

    Vision (``config.vision_encoder``): a from-scratch ``PatchEncoder`` stand-in, or upstream's
    fused DINOv2 + SigLIP timm ViTs (``hvla.modules.vision.FusedViTEncoder``), followed by the
    fused-projector MLP. ``Qwen2BackboneConfig.vla_adapter`` is upstream's layout and prompt;
    ``hvla.modules.upstream`` converts upstream's checkpoints to it. Upstream appends a stop token
    after the queries; under causal attention it changes no feature read here, so it is left out.
    """

    def __init__(self, config: Qwen2BackboneConfig) -> None:
        super().__init__()
        from transformers import AutoModel, AutoTokenizer

        path = Path(config.llm_path)
        if not path.is_dir():
            raise FileNotFoundError(f"Qwen2 checkpoint directory {path} does not exist (nothing is downloaded)")
        self.config = config
        self.language_model = AutoModel.from_pretrained(path, local_files_only=True, dtype=torch.float32)
        model_type = self.language_model.config.model_type
        if model_type != "qwen2":
            raise ValueError(f"{path} holds a {model_type!r} model, expected 'qwen2'")
        self.tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
        if self.tokenizer.pad_token_id is None:
            raise ValueError(f"the tokenizer in {path} has no pad token")
        self._truncated: set[str] = set()
        self.width = self.language_model.config.hidden_size
        self.num_layers = self.language_model.config.num_hidden_layers
        self.vision = self._vision_encoder(config)
        self.vision_projector = VisionProjector(config.vision_width, self.width)
        self.action_queries = nn.Embedding(config.num_action_queries, self.width)
        nn.init.normal_(self.action_queries.weight, std=0.02)

    @staticmethod
    def _vision_encoder(config: Qwen2BackboneConfig) -> nn.Module:
        if config.vision_encoder == "patch":
            return PatchEncoder(config.image_size, config.patch_size, config.vision_width)
        from hvla.modules.vision import FusedViTEncoder

        encoder = FusedViTEncoder(config.timm_models, config.image_size, config.vit_overrides)
        if (encoder.width, encoder.patch_size) != (config.vision_width, config.patch_size):
            raise ValueError(
                f"the fused ViTs {config.timm_models} have width {encoder.width} and patch size {encoder.patch_size}; "
                f"the backbone config says vision_width {config.vision_width}, patch_size {config.patch_size}"
            )
        return encoder

    def _prompts(self, instruction: Any, count: int) -> list[str]:
        texts = instruction_strings(instruction, count)
        if self.config.lowercase_instruction:
            texts = [text.lower() for text in texts]
        return [self.config.prompt_template.format(instruction=text) for text in texts]

    def _tokens(self, prompts: list[str], device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """Right-padded prompt ids and their mask, cut to ``max_instruction_tokens`` (a warning once per prompt cut)."""
        tokens = self.tokenizer(prompts, add_special_tokens=False, padding=True, padding_side="right", return_tensors="pt")
        limit = self.config.max_instruction_tokens
        for prompt, length in zip(prompts, tokens.attention_mask.sum(-1).tolist()):
            if length > limit and prompt not in self._truncated:
                self._truncated.add(prompt)
                warnings.warn(
                    f"prompt {prompt!r} has {length} tokens; the LLM reads the first {limit} (max_instruction_tokens)",
                    stacklevel=3,
                )
        return tokens.input_ids[:, :limit].to(device), tokens.attention_mask[:, :limit].to(device)

    def forward(
        self, agentview: torch.Tensor, wrist: torch.Tensor, instruction: Any
    ) -> tuple[torch.Tensor, torch.Tensor]:
        batch_shape = agentview.shape[:-3]
        vision = self.vision_projector(self.vision([_flatten_batch(agentview), _flatten_batch(wrist)]))
        count, device = vision.shape[0], vision.device
        input_ids, prompt_mask = self._tokens(self._prompts(instruction, count), device)
        head = self.config.prompt_tokens_before_vision
        if not prompt_mask[:, :head].all():
            raise ValueError(f"a prompt has fewer than prompt_tokens_before_vision = {head} tokens")
        words = self.language_model.get_input_embeddings()(input_ids)
        queries = self.action_queries.weight.expand(count, -1, -1)
        ones = prompt_mask.new_ones
        embeddings = torch.cat([words[:, :head], vision, words[:, head:], queries], dim=1)
        mask = torch.cat(
            [prompt_mask[:, :head], ones(count, vision.shape[1]), prompt_mask[:, head:], ones(count, queries.shape[1])], dim=1
        )
        output = self.language_model(
            inputs_embeds=embeddings,
            attention_mask=mask,
            position_ids=(mask.cumsum(-1) - 1).clamp(min=0),
            output_hidden_states=True,
            use_cache=False,
        )
        task_positions = slice(head, head + vision.shape[1])
        return _split_layers(output.hidden_states[1:], task_positions, queries.shape[1], batch_shape)

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        return {
            "vision": [*self.vision.parameters(), *self.vision_projector.parameters()],
            "language_model": list(self.language_model.parameters()),
            "action_queries": [self.action_queries.weight],
        }


def build_backbone(config: BackboneConfig) -> CompactVLBackbone | Qwen2VLABackbone:
    """The backbone module a backbone config describes."""
    if isinstance(config, Qwen2BackboneConfig):
        return Qwen2VLABackbone(config)
    return CompactVLBackbone(config)
