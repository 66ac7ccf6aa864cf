"""Small MLPs that map inputs to the backbone/head width (proprio, health and vision projectors)
and the health-gated residual on the head's chunk."""

import torch
from torch import nn

from hvla.health import NUM_JOINTS, validate_health


def validate_health_batch(health: torch.Tensor) -> None:
    """Raise ValueError naming the problem unless ``health`` is [..., 7] with values in [0, 1].

    The tensor check is one reduction; only on failure is the first bad row handed to
    ``hvla.health.validate_health`` for its per-joint message.
    """
    if not isinstance(health, torch.Tensor) or not health.is_floating_point():
        raise ValueError(f"health must be a floating-point tensor [..., {NUM_JOINTS}], got {health!r}")
    if health.ndim == 0 or health.shape[-1] != NUM_JOINTS:
        raise ValueError(
            f"health must have last dim {NUM_JOINTS} (one value per joint J0..J6), got shape {tuple(health.shape)}"
        )
    valid = (health >= 0) & (health <= 1)  # False for NaN too
    if valid.all():
        return
    rows = health.reshape(-1, NUM_JOINTS)
    first_bad = int(torch.nonzero(~valid.reshape(-1, NUM_JOINTS).all(-1))[0])
    index = tuple(int(i) for i in torch.unravel_index(torch.tensor(first_bad), health.shape[:-1]))
    validate_health(rows[first_bad].detach().cpu().double().numpy(), name=f"health{list(index)}")


class ProprioProjector(nn.Module):
    """Proprio state (normalised, [..., 8]) -> one token of width d: Linear -> GELU -> Linear.

    A NaN or inf state raises ValueError (it would turn the whole chunk into NaN).
    """

    def __init__(self, state_dim: int, width: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(state_dim, width)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(width, width)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        if not torch.isfinite(state).all():
            raise ValueError(f"observation.state must be finite, got {int((~torch.isfinite(state)).sum())} NaN or inf value(s)")
        return self.fc2(self.act(self.fc1(state)))


class HealthProjector(nn.Module):
    """The paper's Health Projector: f_h = W2 GELU(W1 h + b1) + b2, added to the proprio token.

    W2 and b2 start at zero, so f_h = 0 and the conditioned model reproduces the health-blind
    one exactly until training moves them. At hidden = d = 896 it has
    7*896 + 896 + 896*896 + 896 = 810,880 parameters. Health reaches the head only through the
    adapter keys/values of the proprio token (token count unchanged).

    ``healthy_anchored=True`` (not in the paper) projects f_h(h) - f_h(1): a healthy arm then gets
    exactly the base's proprio token however the projector trains, so healthy behaviour cannot
    drift while only the projector learns.
    """

    def __init__(self, hidden_dim: int, width: int, healthy_anchored: bool = False) -> None:
        super().__init__()
        self.fc1 = nn.Linear(NUM_JOINTS, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, width)
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)
        self.healthy_anchored = healthy_anchored

    def _mlp(self, health: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(health.to(self.fc1.weight.dtype))))

    def project(self, health: torch.Tensor) -> torch.Tensor:
        """f_h for a validated health tensor [..., 7]."""
        validate_health_batch(health)
        offset = self._mlp(health)
        if self.healthy_anchored:
            # Same shape as ``health`` on purpose: a [7] or [1, 7] input takes another matmul kernel,
            # whose last bits differ, and a healthy arm would no longer get exactly zero.
            offset = offset - self._mlp(torch.ones_like(health))
        return offset

    def forward(self, proprio_token: torch.Tensor, health: torch.Tensor) -> torch.Tensor:
        return proprio_token + self.project(health)


def weakness_hat_features(health: torch.Tensor, knots: int) -> torch.Tensor:
    """Each joint's weakness 1 - h in a hat basis over ``knots`` evenly spaced points of [0, 1]:
    [..., 7] -> [..., 7 * knots]. Any piecewise-linear function of one joint's weakness is linear
    in these features, so an MLP can learn corrections that rise and fall with it."""
    weakness = (1.0 - health).unsqueeze(-1)
    points = torch.linspace(0.0, 1.0, knots, dtype=weakness.dtype, device=weakness.device)
    return (1.0 - (weakness - points).abs() * (knots - 1)).clamp(min=0.0).flatten(-2)


class HealthResidual(nn.Module):
    """A health-gated correction of the head's normalised chunk (not in the paper).

    chunk + r(chunk, token, h) - r(chunk, token, 1), with r an MLP over the flattened chunk, the
    proprio token and the health in a hat basis (:func:`weakness_hat_features`), whose last layer
    starts at zero: the model starts as its base and a healthy arm always gets the head's chunk
    exactly. The Health Projector's offset reaches the actions only through the frozen head's
    attention, which was trained on the healthy action range; this residual moves each action
    directly, so it can produce commands the head never learnt (the large rotations that make up
    for a weak wrist). The hat basis lets the correction fall again where a weaker joint needs
    less of it (the wrist at w = 0.9 needs far smaller rotations than at 0.5; with h fed raw the
    residual carried the w = 0.5 correction over). Train it on unclipped targets.
    """

    def __init__(self, chunk_size: int, action_dim: int, token_width: int, hidden_dim: int, health_knots: int = 5) -> None:
        super().__init__()
        self.health_knots = health_knots
        self.fc1 = nn.Linear(chunk_size * action_dim + token_width + NUM_JOINTS * health_knots, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, chunk_size * action_dim)
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def _mlp(self, context: torch.Tensor, health: torch.Tensor) -> torch.Tensor:
        features = weakness_hat_features(health.to(context.dtype), self.health_knots)
        return self.fc2(self.act(self.fc1(torch.cat([context, features], dim=-1))))

    def forward(self, chunk: torch.Tensor, proprio_token: torch.Tensor, health: torch.Tensor) -> torch.Tensor:
        """chunk [..., C, A], proprio_token [..., d], health [..., 7] -> corrected chunk [..., C, A]."""
        validate_health_batch(health)
        context = torch.cat([chunk.flatten(-2), proprio_token], dim=-1)
        # Both terms with same-shaped inputs, so a healthy arm's correction is exactly zero (see HealthProjector).
        correction = self._mlp(context, health) - self._mlp(context, torch.ones_like(health))
        return chunk + correction.unflatten(-1, chunk.shape[-2:])


class VisionProjector(nn.Module):
    """VLA-Adapter's fused-vision projector: Linear(v, 4v) -> GELU -> Linear(4v, d) -> GELU -> Linear(d, d)."""

    def __init__(self, vision_width: int, width: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(vision_width, 4 * vision_width)
        self.fc2 = nn.Linear(4 * vision_width, width)
        self.fc3 = nn.Linear(width, width)
        self.act = nn.GELU()

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return self.fc3(self.act(self.fc2(self.act(self.fc1(patches)))))
