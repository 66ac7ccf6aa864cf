"""VLA-Adapter's bridge-attention ("Pro") action head.

A chunk latent x of C = 8 tokens starts from a zero input (noise in training) and goes through
one block per backbone layer. Block i attends, with one softmax, over three key/value sources,
each with its own projections: the chunk itself (self), the adapter tokens [action-query states
of backbone layer i+1 ; proprio token] and the task tokens (layer i+1's vision features). Task
logits are scaled by tanh(g), g a learned scalar per block initialised at 0.

Parameter count for width d, L blocks, action dim A (stem input A*d):
    stem   LayerNorm(A d) + Linear(A d, d)          = 2 A d + A d^2 + d
    block  8 Linear(d, d) (q, k/v x 3 sources, o)  = 8 (d^2 + d)
           + MLP LayerNorm(d) + Linear(d, d)        = 2 d + d^2 + d
           + gate g                                 = 1            -> 9 d^2 + 11 d + 1
    output LayerNorm(d) + Linear(d, A)              = 2 d + A d + A
At the paper size (d = 896, L = 24, A = 7): 5,633,152 + 24 * 7,235,201 + 8,071 = 179,286,047,
the spec's "about 179M". Upstream's checkpoints also carry an unused FiLM Linear(d, 2d) per
block (about 218M in all); it is left out here.

Names follow upstream's ``MLPResNetBlock_Pro`` inside blocks (``q_proj``, ``k_self``, ...,
``gating_factor``, ``ffn``); at the top level upstream ``layer_norm1``/``fc1`` are ``stem_norm``/
``stem_proj``, ``mlp_resnet_blocks`` is ``blocks``, ``layer_norm2``/``fc2`` are ``out_norm``/
``out_proj``. No converter for upstream checkpoints is provided.
"""

import torch
import torch.nn.functional as F
from torch import nn

from hvla.modules.configs import ActionHeadConfig

RopeTable = tuple[torch.Tensor, torch.Tensor]


class RotaryEmbedding(nn.Module):
    """Rotary position tables in upstream VLA-Adapter's exact formulation.

    Upstream builds cos/sin as ``cat([freqs, freqs])`` (half-split layout) but rotates adjacent
    pairs (x0, x1), (x2, x3), ...; so a pair mixes two frequencies and the map is not a pure
    rotation. It is kept as is, because trained head weights depend on it.
    """

    def __init__(self, head_dim: int, base: float) -> None:
        super().__init__()
        inv_freq = 1.0 / (base ** (torch.arange(0, head_dim, 2, dtype=torch.float32) / head_dim))
        self.register_buffer("inv_freq", inv_freq, persistent=False)

    def table(self, length: int, dtype: torch.dtype) -> RopeTable:
        """cos and sin, each [length, head_dim], for positions 0..length-1."""
        positions = torch.arange(length, device=self.inv_freq.device, dtype=self.inv_freq.dtype)
        angles = torch.outer(positions, self.inv_freq)
        angles = torch.cat([angles, angles], dim=-1)
        return angles.cos().to(dtype), angles.sin().to(dtype)


def apply_rotary(x: torch.Tensor, table: RopeTable) -> torch.Tensor:
    """Rotate [..., length, head_dim] by a table from ``RotaryEmbedding.table``."""
    cos, sin = table
    x_even, x_odd = x[..., ::2], x[..., 1::2]
    rotated = torch.stack((-x_odd, x_even), dim=-1).flatten(-2)
    return x * cos + rotated * sin


class BridgeAttentionBlock(nn.Module):
    """One Pro block: x <- ReLU(Linear(LayerNorm(x + attn(x, adapter, task))))."""

    def __init__(self, width: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.q_proj = nn.Linear(width, width)
        self.k_self = nn.Linear(width, width)
        self.v_self = nn.Linear(width, width)
        self.k_adapter = nn.Linear(width, width)
        self.v_adapter = nn.Linear(width, width)
        self.k_task = nn.Linear(width, width)
        self.v_task = nn.Linear(width, width)
        self.o_proj = nn.Linear(width, width)
        self.gating_factor = nn.Parameter(torch.zeros(1))
        self.ffn = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width), nn.ReLU())

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        return x.unflatten(-1, (self.num_heads, -1)).transpose(1, 2)

    def forward(
        self,
        x: torch.Tensor,
        adapter: torch.Tensor,
        task: torch.Tensor,
        rope: tuple[RopeTable, RopeTable, RopeTable],
    ) -> torch.Tensor:
        """x [N, C, d], adapter [N, Ka, d], task [N, Kt, d]; rope tables for C, Ka and Kt positions."""
        rope_self, rope_adapter, rope_task = rope
        query = apply_rotary(self._heads(self.q_proj(x)), rope_self)
        key_self = apply_rotary(self._heads(self.k_self(x)), rope_self)
        key_adapter = apply_rotary(self._heads(self.k_adapter(adapter)), rope_adapter)
        key_task = apply_rotary(self._heads(self.k_task(task)), rope_task)
        # Scaling the task keys by tanh(g) scales exactly the task logits, inside one softmax.
        keys = torch.cat([key_self, key_adapter, torch.tanh(self.gating_factor) * key_task], dim=2)
        values = torch.cat(
            [self._heads(self.v_self(x)), self._heads(self.v_adapter(adapter)), self._heads(self.v_task(task))],
            dim=2,
        )
        attended = F.scaled_dot_product_attention(query, keys, values)
        return self.ffn(x + self.o_proj(attended.transpose(1, 2).flatten(2)))


class BridgeAttentionActionHead(nn.Module):
    """Per-layer backbone features + proprio token -> normalised action chunk [..., C, A].

    Inputs: ``task_features`` [..., L, Kt, d] and ``action_query_features`` [..., L, Q, d], where
    index i holds backbone layer i+1 (embeddings excluded), read by block i; ``proprio_token``
    [..., d], appended to the action-query states as the adapter source.
    """

    def __init__(self, config: ActionHeadConfig) -> None:
        super().__init__()
        self.config = config
        width, stem_width = config.width, config.action_dim * config.width
        self.stem_norm = nn.LayerNorm(stem_width)
        self.stem_proj = nn.Linear(stem_width, width)
        self.blocks = nn.ModuleList(BridgeAttentionBlock(width, config.num_heads) for _ in range(config.num_blocks))
        self.out_norm = nn.LayerNorm(width)
        self.out_proj = nn.Linear(width, config.action_dim)
        self.rope = RotaryEmbedding(width // config.num_heads, config.rope_base)

    def forward(
        self,
        task_features: torch.Tensor,
        action_query_features: torch.Tensor,
        proprio_token: torch.Tensor,
    ) -> torch.Tensor:
        config = self.config
        batch_shape = proprio_token.shape[:-1]
        if task_features.shape[-3] != config.num_blocks or action_query_features.shape[-3] != config.num_blocks:
            raise ValueError(
                f"action head has {config.num_blocks} blocks but got features of "
                f"{task_features.shape[-3]} (task) / {action_query_features.shape[-3]} (queries) layers"
            )
        task = task_features.reshape(-1, *task_features.shape[-3:])
        queries = action_query_features.reshape(-1, *action_query_features.shape[-3:])
        proprio = proprio_token.reshape(-1, 1, 1, config.width).expand(-1, config.num_blocks, 1, -1)
        adapter = torch.cat([queries, proprio], dim=2)

        stem_input = task.new_zeros(task.shape[0], config.chunk_size, config.action_dim * config.width)
        if self.training and config.stem_noise_std > 0:
            # As upstream: one perturbation of the chunk input, shared across the batch.
            stem_input = stem_input + config.stem_noise_std * torch.randn_like(stem_input[0])
        x = F.relu(self.stem_proj(self.stem_norm(stem_input)))

        rope = (
            self.rope.table(config.chunk_size, x.dtype),
            self.rope.table(adapter.shape[2], x.dtype),
            self.rope.table(task.shape[2], x.dtype),
        )
        for index, block in enumerate(self.blocks):
            x = block(x, adapter[:, index], task[:, index], rope)
        return self.out_proj(self.out_norm(x)).reshape(*batch_shape, config.chunk_size, config.action_dim)
