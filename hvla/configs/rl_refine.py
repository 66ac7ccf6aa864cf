"""The configuration of ``recipes/rl_refine.py``: the BC checkpoint, the refinement run, the evaluation."""

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from hvla.configs import EvalConfig, require
from hvla.health import NUM_JOINTS
from hvla.modules import PAPER_TRAINABLE_GROUPS
from hvla.trainers.residual import ResidualPPOConfig
from hvla.trainers.residual_sac import ResidualSACConfig
from hvla.trainers.rl import RefineConfig

#: ``--algorithm``: a per-step residual on the frozen policy (PPO, or SAC with expert prior data), or chunk-level
#: PPO / GRPO on the policy itself.
ALGORITHMS = ("residual_ppo", "residual_sac", "chunk_ppo")

#: The best shipped health-conditioned model: ``recipes/bc_finetune.py`` on the broad_health preset with the head trained
#: (docs/results.md, "Fine-tuning over health's whole range").
BC_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "health_broad_head"


@dataclass
class RefineEvalConfig(EvalConfig):
    """The degraded grid before and after refinement, on evaluation init states."""

    # Degraded joints of the grid (0..6).
    joints: tuple[int, ...] = (1, 3, 5)
    # Episodes per task and condition (0 skips both evaluations).
    episodes_per_cell: int = 1


@dataclass
class RLRefineConfig:
    """Refine a health-conditioned BC policy under random health vectors: a per-step residual (PPO, or SAC with
    expert prior data), or the chunk-level baseline (PPO or GRPO-style)."""

    # The health-conditioned BC checkpoint to refine (default: the best shipped one, checkpoints/health_broad_head).
    checkpoint: Path = BC_CHECKPOINT
    # chunk_ppo (chunk-level PPO / GRPO on the policy, --refine.*), residual_ppo (a per-step residual on the frozen
    # policy, --residual.*) or residual_sac (that residual off-policy with expert prior data, --sac.*); the default is
    # the one measured not to lose to its BC start (docs/rl.md).
    algorithm: str = "chunk_ppo"
    residual: ResidualPPOConfig = field(default_factory=ResidualPPOConfig)
    sac: ResidualSACConfig = field(default_factory=ResidualSACConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    # Policy parameter groups that train (the RL heads always do).
    trainable: tuple[str, ...] = PAPER_TRAINABLE_GROUPS
    eval: RefineEvalConfig = field(default_factory=RefineEvalConfig)
    # Where the run, the refined model and the evaluation go.
    output: Path = Path("outputs/rl_refine")
    # TorchRL logger: csv, tensorboard, wandb, ...
    logger: str = "csv"
    # Torch threads (on a busy 2-core machine more threads slow the policy down).
    threads: int = 1

    def __post_init__(self) -> None:
        self.trainable = tuple(self.trainable)
        require(self.algorithm in ALGORITHMS, f"--algorithm must be one of {list(ALGORITHMS)}, got {self.algorithm!r}")
        refine = self.refine
        for name in ("iterations", "episodes_per_iteration", "ppo_epochs", "minibatch_size", "max_episode_steps", "num_envs"):
            require(getattr(refine, name) >= 1, f"--refine.{name} must be >= 1, got {getattr(refine, name)}")
        for name in ("lr", "critic_lr"):
            require(getattr(refine, name) > 0, f"--refine.{name} must be > 0, got {getattr(refine, name)}")
        low, high = refine.weakness
        require(
            0.0 <= low <= high <= 1.0,
            f"--refine.weakness must be [low, high] with 0 <= low <= high <= 1, got {list(refine.weakness)}",
        )
        bad = [n for n in refine.num_degraded if n not in range(1, NUM_JOINTS + 1)]
        require(
            bool(refine.num_degraded) and not bad,
            f"--refine.num_degraded must be counts in 1..{NUM_JOINTS}, got {list(refine.num_degraded)}",
        )
        require(
            0.0 <= refine.healthy_probability <= 1.0,
            f"--refine.healthy_probability must lie in [0, 1], got {refine.healthy_probability}",
        )
        require(self.threads >= 1, f"--threads must be >= 1, got {self.threads}")
        manifest = self.checkpoint / "config.json"
        require(
            manifest.is_file(),
            f"--checkpoint {self.checkpoint}: no checkpoint there (missing config.json); make the "
            f"default one with `python recipes/bc_finetune.py`, or pass another",
        )
        require(
            json.loads(manifest.read_text())["config"]["use_health"],
            f"--checkpoint {self.checkpoint} is health-blind; refine a health-conditioned one (recipes/bc_finetune.py)",
        )

    def projection_target(self) -> RefineConfig:
        """This run's settings at the CPU run's length (``RefineConfig``'s defaults), with whole groups per iteration."""
        cpu = RefineConfig()
        episodes = cpu.episodes_per_iteration
        if self.refine.advantage == "group":
            episodes = -(-episodes // self.refine.group_size) * self.refine.group_size
        return dataclasses.replace(
            self.refine,
            iterations=cpu.iterations,
            episodes_per_iteration=episodes,
            max_episode_steps=cpu.max_episode_steps,
            ppo_epochs=cpu.ppo_epochs,
            minibatch_size=cpu.minibatch_size,
        )
