"""The configuration of ``recipes/train_estimator.py``: the episodes it records, the estimator, its fit."""

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hvla.configs import require
from hvla.data.collection import EpisodeSpec, random_plan
from hvla.envs import EnvBackend, HealthDistribution
from hvla.envs.tasks import EVAL_INIT_STATES, TRAIN_INIT_STATES
from hvla.modules import HealthEstimator, HealthEstimatorConfig
from hvla.trainers.estimator import FitConfig


@dataclass(frozen=True)
class EstimatorHealth(HealthDistribution):
    """The recorded episodes' health (``hvla.envs.HealthDistribution``; every field is a flag, e.g.
    ``--health.num_degraded "[1, 2, 3]" --health.onset_probability 0.5``)."""

    # Share of fully healthy episodes.
    healthy_probability: float = 0.15
    # The possible numbers of degraded joints (drawn uniformly).
    num_degraded: int | tuple[int, ...] = (1, 2)
    # The weakness range w = 1 - h (continuous) or levels.
    weakness: tuple[float, ...] = (0.1, 0.95)
    continuous: bool = True
    # Share of degraded episodes whose failure strikes mid-episode, and the range of the onset step.
    onset_probability: float = 0.4
    onset_steps: tuple[int, int] = (10, 60)


@dataclass
class TrainEstimatorConfig:
    """Record episodes under random health and fit a HealthEstimator to the true health of every frame."""

    # The estimator goes to <output>/model, the report (CSVs, onset plot) to <output>/report.
    output: Path = Path("outputs/estimator")
    # Training episodes (training init states) and held-out episodes (evaluation init states, no noise) of the report.
    episodes: int = 300
    validation_episodes: int = 60
    health: EstimatorHealth = field(default_factory=EstimatorHealth)
    # Each training episode's DART noise std on the executed actions is drawn uniformly in [0, execution_noise].
    execution_noise: float = 0.3
    # A health-conditioned checkpoint that plays a share of the training episodes told the true health (null: the expert only).
    policy: Path | None = None
    policy_share: float = 0.1
    # An estimator the --policy acts on instead of the truth (a DAgger round: the states a policy reaches when it
    # acts on an estimate, labelled with the true health; its window must be --estimator.window; null: the truth).
    policy_estimator: Path | None = None
    # --policy only: held-out onset episodes it then plays acting on the new estimate, drawn in report/policy_onset_plot.png.
    onset_examples: int = 4
    estimator: HealthEstimatorConfig = field(default_factory=HealthEstimatorConfig)
    # Also measure the estimate as a HealthLatch of this many confirm steps holds it (report/held; null: not).
    latch: int | None = None
    fit: FitConfig = field(default_factory=FitConfig)
    # Processes playing episodes.
    workers: int = 1
    seed: int = 0
    env: EnvBackend = field(default_factory=EnvBackend)

    def __post_init__(self) -> None:
        for name in ("episodes", "validation_episodes", "workers"):
            require(getattr(self, name) >= 1, f"--{name} must be >= 1, got {getattr(self, name)}")
        require(
            0.0 <= self.execution_noise <= 1.0, f"--execution_noise must lie in [0, 1] action units, got {self.execution_noise}"
        )
        require(0.0 <= self.policy_share <= 1.0, f"--policy_share must lie in [0, 1], got {self.policy_share}")
        require(self.onset_examples >= 0, f"--onset_examples must be >= 0, got {self.onset_examples}")
        require(self.latch is None or self.latch >= 1, f"--latch must be >= 1 confirm steps, got {self.latch}")
        require(self.policy is None or (self.policy / "config.json").is_file(), f"--policy {self.policy}: no checkpoint there")
        if self.policy_estimator is not None:
            require(self.policy is not None, "--policy_estimator needs --policy (the checkpoint that acts on its estimate)")
            try:
                acting = HealthEstimator.from_pretrained(self.policy_estimator).config
            except (OSError, ValueError) as err:
                raise ValueError(f"--policy_estimator {self.policy_estimator}: {err}") from None
            require(
                acting.window == self.estimator.window,
                f"--policy_estimator {self.policy_estimator} reads a {acting.window}-step window and --estimator.window is "
                f"{self.estimator.window}: the recorded window is the one both read, so give --estimator.window {acting.window}",
            )
        for name in ("steps", "batch_size"):
            require(getattr(self.fit, name) >= 1, f"--fit.{name} must be >= 1, got {getattr(self.fit, name)}")
        require(self.fit.lr > 0, f"--fit.lr must be > 0, got {self.fit.lr}")

    @property
    def policy_episodes(self) -> int:
        """How many of the training episodes the --policy plays (the first ones of the plan)."""
        return 0 if self.policy is None else round(self.policy_share * self.episodes)

    def training_plan(self) -> list[EpisodeSpec]:
        """Random tasks, training init states and health, each with its own noise std."""
        rng = np.random.default_rng(self.seed)
        plan = random_plan(self.episodes, self.health, TRAIN_INIT_STATES, seed=self.seed)
        return [dataclasses.replace(spec, execution_noise=float(rng.uniform(0.0, self.execution_noise))) for spec in plan]

    def validation_plan(self) -> list[EpisodeSpec]:
        """Held-out episodes: evaluation init states, another seed, no noise (as the policy is deployed)."""
        return random_plan(self.validation_episodes, self.health, EVAL_INIT_STATES, seed=self.seed + 1)

    def policy_onset_plan(self) -> list[EpisodeSpec]:
        """The first ``onset_examples`` held-out episodes with an onset (none without --policy)."""
        onsets = [spec for spec in self.validation_plan() if spec.onset_step is not None]
        return onsets[: self.onset_examples] if self.policy is not None else []
