"""``HealthEstimator``: the health vector inferred from the arm's own recent motion.

A weak motor shows in how its joint answers the commands (it sags under gravity, lags, stops
short of a shrunken range); a joint the task leaves at rest shows nothing. The estimator reads
the window of the last K steps that :func:`hvla.envs.proprio_window.proprio_window` keeps in the
env (joint angles, velocities and commanded torques, end-effector state, the executed actions) and writes
``("observation", "health_estimate")`` [7] in [0, 1]. Put it before a policy built with
``health_key=HEALTH_ESTIMATE_KEY`` to act on the estimate instead of the truth::

    estimator = HealthEstimator.from_pretrained("checkpoints/health_estimator")
    env = TransformedEnv(DegradedArmEnv(), Compose(estimator.env_transforms(), InitTracker()))
    policy = HealthConditionedVLA.from_pretrained("checkpoints/health_broad_head", health_key=HEALTH_ESTIMATE_KEY)
    actor = TensorDictSequential(estimator, ChunkedPolicy(policy))
"""

import os

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs import Compose
from torchrl.modules import MLP

from hvla.envs.proprio_window import proprio_window
from hvla.health import NUM_JOINTS
from hvla.keys import HEALTH_ESTIMATE_KEY, PROPRIO_FRAME_DIM, PROPRIO_WINDOW_KEY
from hvla.modules.configs import HealthEstimatorConfig
from hvla.modules.normalization import BoundsQ99Normalizer
from hvla.modules.policy import read_checkpoint, write_pretrained

#: Channels per step the network reads: the frame and its difference from the step before.
FEATURE_DIM = 2 * PROPRIO_FRAME_DIM
#: What a frame holds, for error messages.
_FRAME_LAYOUT = "joint_pos 7, joint_vel 7, joint_torque 7, state 8, action 7"
_STATISTICS_ROWS = 2**24 // FEATURE_DIM // 2


def window_features(window: torch.Tensor) -> torch.Tensor:
    """[..., K, F] windows -> [..., K, 2F]: each frame and its change since the previous one (0 for the first)."""
    return torch.cat([window, window.diff(dim=-2, prepend=window[..., :1, :])], dim=-1)


class HealthEstimatorNet(nn.Module):
    """[..., K, PROPRIO_FRAME_DIM] proprioception windows -> [..., 7] health in [0, 1] (1 for the joints it does not estimate)."""

    def __init__(self, config: HealthEstimatorConfig) -> None:
        super().__init__()
        self.window = config.window
        self.normalizer = BoundsQ99Normalizer(FEATURE_DIM)
        estimated = torch.zeros(NUM_JOINTS, dtype=torch.bool)
        estimated[list(config.joints)] = True
        # Derived from the config, so not saved: a checkpoint cannot contradict its config here.
        self.register_buffer("estimated", estimated, persistent=False)
        self.mlp = MLP(
            in_features=config.window * FEATURE_DIM,
            out_features=NUM_JOINTS,
            num_cells=list(config.hidden_dims),
            activation_class=nn.ELU,
        )

    def check_window(self, window: torch.Tensor) -> None:
        """ValueError unless ``window`` is a finite [..., K, PROPRIO_FRAME_DIM] window of this estimator's K."""
        expected = (self.window, PROPRIO_FRAME_DIM)
        if window.dim() < 2 or tuple(window.shape[-2:]) != expected:
            raise ValueError(
                f"health estimator: the window must be [..., {self.window}, {PROPRIO_FRAME_DIM}] (the last {self.window} steps of "
                f"{_FRAME_LAYOUT}), got shape {tuple(window.shape)}: build the env with "
                f"proprio_window({self.window}) (HealthEstimator.env_transforms())"
            )
        finite = torch.isfinite(window)
        if not finite.all():
            steps = sorted({int(i) for i in torch.nonzero(~finite)[:, -2]})
            raise ValueError(f"health estimator: the window holds NaN or inf values (at steps {steps} of {self.window})")

    def set_normalization(self, windows: torch.Tensor) -> None:
        """Per-channel q01/q99 of the features of training ``windows`` [N, K, PROPRIO_FRAME_DIM] (of at most
        ``_STATISTICS_ROWS`` evenly spaced ones: ``torch.quantile`` takes 2**24 values at most)."""
        self.check_window(windows)
        features = window_features(windows).reshape(-1, FEATURE_DIM)
        features = features[:: max(1, len(features) // _STATISTICS_ROWS)]
        q01, q99 = torch.quantile(features, torch.tensor([0.01, 0.99]), dim=0)
        self.normalizer.set_statistics(q01, q99, "health estimator features")

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        self.check_window(window)
        features = self.normalizer.normalize(window_features(window), clip=False)
        estimate = torch.sigmoid(self.mlp(features.flatten(-2)))
        return torch.where(self.estimated, estimate, torch.ones_like(estimate))


class HealthEstimator(TensorDictModule):
    """``PROPRIO_WINDOW_KEY`` [..., K, PROPRIO_FRAME_DIM] -> ``HEALTH_ESTIMATE_KEY`` [..., 7] in [0, 1] (see the module docstring)."""

    def __init__(
        self,
        config: HealthEstimatorConfig | None = None,
        window_key: NestedKey = PROPRIO_WINDOW_KEY,
        estimate_key: NestedKey = HEALTH_ESTIMATE_KEY,
    ) -> None:
        config = config if config is not None else HealthEstimatorConfig()
        super().__init__(HealthEstimatorNet(config), in_keys=[window_key], out_keys=[estimate_key])
        self.config = config

    @property
    def net(self) -> HealthEstimatorNet:
        return self.module

    def env_transforms(self) -> Compose:
        """The env transforms that keep this estimator's window (put them first in the env's ``Compose``)."""
        return proprio_window(self.config.window)

    def save_pretrained(self, directory: str | os.PathLike) -> None:
        """Weights and ``config.json``, in the policy's checkpoint format (``hvla.modules.policy.write_pretrained``)."""
        write_pretrained(directory, self.state_dict(), self.config.to_dict())

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, weights_digest: str | None = None) -> "HealthEstimator":
        """Load a ``save_pretrained`` directory (verified; ``weights_digest`` demands those weights), in eval mode."""
        manifest, tensors, _ = read_checkpoint(directory, weights_digest)
        try:
            config = HealthEstimatorConfig.from_dict(manifest["config"])
        except ValueError as err:
            raise ValueError(f"{directory} is not a health estimator checkpoint: {err}") from None
        saved = tensors.get("module.normalizer.q01")  # one statistic per feature: two per frame channel
        if saved is not None and saved.numel() != FEATURE_DIM:
            raise ValueError(
                f"{directory}: an estimator of {saved.numel() // 2}-channel frames, and this hvla's frame has "
                f"{PROPRIO_FRAME_DIM} ({_FRAME_LAYOUT}): train it again with recipes/train_estimator.py"
            )
        estimator = cls(config)
        estimator.load_state_dict(tensors)
        return estimator.eval()


class HealthLatch(TensorDictModuleBase):
    """Holds a weakness once it is seen: the estimate, per joint, never rises again within an episode.

    A joint at rest shows nothing of its weakness, so the estimator's output climbs back to
    healthy when the arm stops moving the weak joint; a motor does not recover mid-task. Each
    step the latch takes, per joint, the highest estimate of the last ``confirm_steps`` steps
    (a weakness counts once it has lasted that long, so a brief false alarm does not), and keeps
    the lowest of those seen since the episode started (``init_key``, TorchRL's ``InitTracker``).
    Before ``confirm_steps`` estimates, the missing ones read healthy. It writes the held
    estimate over ``estimate_key``; put it after the estimator. Like ``ChunkedPolicy`` it keeps
    its state in the module: use one per env (or batched env) stream.
    """

    def __init__(
        self, confirm_steps: int, estimate_key: NestedKey = HEALTH_ESTIMATE_KEY, init_key: NestedKey = "is_init"
    ) -> None:
        super().__init__()
        if confirm_steps < 1:
            raise ValueError(f"HealthLatch: confirm_steps must be >= 1, got {confirm_steps}")
        self.confirm_steps = confirm_steps
        self.estimate_key, self.init_key = estimate_key, init_key
        self.in_keys, self.out_keys = [estimate_key, init_key], [estimate_key]
        self._recent: torch.Tensor | None = None  # [*batch, confirm_steps, 7], the newest last
        self._held: torch.Tensor | None = None  # [*batch, 7]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        estimate = tensordict.get(self.estimate_key)
        is_init = tensordict.get(self.init_key, None)
        if is_init is None:
            raise KeyError(f"HealthLatch needs {self.init_key!r} to know where episodes start: add torchrl.envs.InitTracker() to the env")
        batch = estimate.shape[:-1]
        if self._held is None or self._held.shape != estimate.shape:
            self._recent = estimate.new_ones(*batch, self.confirm_steps, estimate.shape[-1])
            self._held = estimate.new_ones(estimate.shape)
        new_episode = is_init.reshape(batch)
        self._recent[new_episode] = 1.0
        self._held[new_episode] = 1.0
        self._recent = torch.cat([self._recent[..., 1:, :], estimate.unsqueeze(-2)], dim=-2)
        self._held = torch.minimum(self._held, self._recent.amax(dim=-2))
        return tensordict.set(self.estimate_key, self._held.clone())
