"""BOUNDS_Q99 normalisation of proprio state and actions, stored as model buffers.

Normalise: y = clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1) (the clip can be lifted for
training targets beyond the statistics' range); dims with q01 == q99 map to 0. Unnormalise
(the inverse on [-1, 1], as upstream: not clipped, so the env or a transform owns action
limits): x = (y + 1) / 2 * (q99 - q01 + 1e-8) + q01. Dims listed as unnormalised pass through
both ways; for actions that is the gripper, so the env convention (-1 open, +1 close) holds end
to end, in the dataset, the normalised chunk and the executed action. A model whose head uses
another gripper convention (upstream VLA-Adapter: 1 open, 0 close) carries a
``GripperConvention``: the action normaliser maps its gripper to the env's and targets back.

torchrl's ``ActionScaling`` is a plain affine map; it has neither the clip, the degenerate-dim
rule nor the pass-through mask, and its statistics would not travel with the model.
"""

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

#: Keys of the dataset statistics dict (LeRobot feature names) that the policy reads.
STATE_STATS_KEY = "observation.state"
ACTION_STATS_KEY = "action"
_EPS = 1e-8


@dataclass(frozen=True)
class GripperConvention:
    """The values a head's gripper dim ``dim`` takes for open and close, against the env's -1 open / +1 close.

    ``to_env`` is the affine map between the two (then the sign, with ``binarize``, as upstream
    executes its actions); ``from_env`` its inverse, for training targets.
    """

    dim: int
    open_value: float
    close_value: float
    binarize: bool = False

    def to_env(self, value: torch.Tensor) -> torch.Tensor:
        env = 2 * (value - self.open_value) / (self.close_value - self.open_value) - 1
        return env.sign() if self.binarize else env

    def from_env(self, env: torch.Tensor) -> torch.Tensor:
        return self.open_value + (env + 1) / 2 * (self.close_value - self.open_value)

    def apply(self, x: torch.Tensor, to_env: bool) -> torch.Tensor:
        """``x`` [..., size] with its gripper dim mapped to the env's convention, or from it."""
        gripper = x[..., self.dim]
        mapped = self.to_env(gripper) if to_env else self.from_env(gripper)
        return torch.cat([x[..., : self.dim], mapped.unsqueeze(-1), x[..., self.dim + 1 :]], dim=-1)


class BoundsQ99Normalizer(nn.Module):
    """Per-dim q01/q99 normaliser; ``forward`` normalises, or unnormalises when ``inverse``.

    The default statistics (q01 = -1, q99 = 1) make both directions the identity on [-1, 1],
    i.e. a model without dataset statistics works in env units. ``gripper`` (an unnormalised dim)
    is mapped to the env's convention by ``unnormalize`` and from it by ``normalize``.
    """

    def __init__(
        self, size: int, unnormalized_dims: tuple[int, ...] = (), inverse: bool = False, gripper: GripperConvention | None = None
    ) -> None:
        super().__init__()
        if gripper is not None and gripper.dim not in unnormalized_dims:
            raise ValueError(f"the gripper dim {gripper.dim} must be one of the unnormalised dims {unnormalized_dims}")
        self.inverse = inverse
        self.gripper = gripper
        self.register_buffer("q01", -torch.ones(size))
        self.register_buffer("q99", torch.ones(size))
        normalized = torch.ones(size, dtype=torch.bool)
        normalized[list(unnormalized_dims)] = False
        # Derived from the config, so not saved: a checkpoint cannot contradict its config here.
        self.register_buffer("normalized_dims", normalized, persistent=False)

    def set_statistics(self, q01: Any, q99: Any, name: str) -> None:
        """Copy q01/q99 (tensor, array or list of ``size`` numbers) into the buffers."""
        size = self.q01.shape[0]
        low = torch.as_tensor(q01, dtype=torch.float32)
        high = torch.as_tensor(q99, dtype=torch.float32)
        for label, value in (("q01", low), ("q99", high)):
            if value.shape != (size,):
                raise ValueError(f"{name}.{label} must have shape ({size},), got {tuple(value.shape)}")
            if not torch.isfinite(value).all():
                raise ValueError(f"{name}.{label} must be finite, got {value.tolist()}")
        if (high < low).any():
            raise ValueError(f"{name}: q99 < q01 in dims {torch.nonzero(high < low).flatten().tolist()}")
        self.q01.copy_(low)
        self.q99.copy_(high)

    def normalize(self, x: torch.Tensor, clip: bool = True) -> torch.Tensor:
        if self.gripper is not None:
            x = self.gripper.apply(x, to_env=False)
        span = self.q99 - self.q01
        y = 2 * (x - self.q01) / (span + _EPS) - 1
        if clip:
            y = y.clamp(-1, 1)
        y = torch.where(span == 0, torch.zeros_like(y), y)
        return torch.where(self.normalized_dims, y, x)

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        x = torch.where(self.normalized_dims, (y + 1) / 2 * (self.q99 - self.q01 + _EPS) + self.q01, y)
        return x if self.gripper is None else self.gripper.apply(x, to_env=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.unnormalize(x) if self.inverse else self.normalize(x)


def feature_statistics(stats: Mapping[str, Mapping[str, Any]], feature: str) -> tuple[Any, Any]:
    """``(q01, q99)`` of ``feature`` in a dataset stats dict ``{feature: {"q01": .., "q99": ..}}``."""
    if feature not in stats:
        raise KeyError(f"normalisation stats have no {feature!r} entry; got {sorted(stats)}")
    entry = stats[feature]
    missing = [k for k in ("q01", "q99") if k not in entry]
    if missing:
        raise KeyError(f"normalisation stats for {feature!r} lack {missing}; got {sorted(entry)}")
    return entry["q01"], entry["q99"]
