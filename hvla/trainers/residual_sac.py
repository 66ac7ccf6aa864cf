"""Residual SAC (RLPD): the per-step residual of :mod:`hvla.modules.residual` trained off-policy.

The same frozen chunk policy, batched env and residual actor as residual PPO
(:mod:`hvla.trainers.residual`, whose loop :func:`train_residual_sac` shares), with the pieces of
RLPD (Ball et al. 2023) as ResFiT and Policy Decorator use them on a residual:

- torchrl's ``SACLoss`` (v2, automatic entropy temperature) on a tanh-squashed residual
  (``ResidualSpec.tanh``: bounded actions) and LayerNorm Q critics (:class:`~hvla.modules.residual.ResidualQCritic`,
  asymmetric: they read the privileged state), with Polyak-averaged targets (``SoftUpdate``);
- two ``TensorDictReplayBuffer``: the online transitions, and prior data recorded once at the
  start, the scripted expert's transitions as residual actions
  (:func:`~hvla.trainers.residual_transitions.record_prior_transitions`); every minibatch draws
  ``prior_fraction`` of its rows from the prior data (RLPD's symmetric sampling at 0.5);
- ``utd_ratio`` gradient updates per collected transition (RLPD's high update-to-data ratio).

Checkpoints hold the residual, the whole loss module (Q critics, their targets, the
temperature), the optimiser, both replay buffers, the RNG and the history. On resume, the
episodes in flight restart and each row's last held-back transition
(:class:`~hvla.trainers.residual_transitions.ResidualTransitions`) is dropped, so a resumed run
is not bit-identical to an uninterrupted one.
"""

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SACLoss, SoftUpdate

from hvla.keys import ACTION_DIM
from hvla.modules import HealthConditionedVLA
from hvla.modules.residual import (
    RESIDUAL_INPUT_KEYS,
    RESIDUAL_LOG_PROB_KEY,
    RESIDUAL_QVALUE_KEY,
    RESIDUAL_SAMPLE_KEY,
    ResidualActor,
    ResidualQCritic,
    ResidualSpec,
    make_residual_actor,
    make_residual_qvalue,
)
from hvla.trainers.residual import (
    ACTOR_FILE,
    ResidualAlgorithm,
    ResidualConfig,
    ResidualResult,
    make_residual_collector,
    run_residual_training,
)
from hvla.trainers.residual_transitions import ResidualTransitions, record_prior_transitions


@dataclass
class ResidualSACConfig(ResidualConfig):
    """Settings of :func:`train_residual_sac` (``--sac.*``). Defaults are the CPU run; ``tiny()`` is a smoke test (two
    iterations of 2 arms x 16 steps with a little prior data)."""

    # Iterations (one batch of num_envs x steps_per_env online transitions, then its updates).
    iterations: int = 600
    # Steps each arm takes per iteration.
    steps_per_env: int = 16
    # Minibatch rows per gradient update (online and prior together).
    batch_size: int = 256
    # Gradient updates per collected online transition (the update-to-data ratio).
    utd_ratio: float = 0.5
    # Share of each minibatch drawn from the prior data (RLPD: 0.5; 0 trains on online data only).
    prior_fraction: float = 0.5
    # Expert transitions recorded as prior data before training.
    prior_transitions: int = 20_000
    # Online transitions kept (the oldest are overwritten).
    buffer_size: int = 200_000
    # Online transitions collected before the first update.
    warmup_transitions: int = 2_048
    # Q critics (SAC's clipped double Q takes the minimum over them).
    num_qvalue_nets: int = 2
    # Polyak rate of the target critics.
    tau: float = 0.005
    # Initial entropy temperature and its learning rate (tuned towards SAC's target entropy, -7).
    alpha_init: float = 0.1
    alpha_lr: float = 3e-4
    # Updates that train the critics alone before the actor starts (its first gradients follow an untrained Q).
    critic_warmup_updates: int = 0
    # Weight of the penalty on the deterministic correction, mean tanh(loc)^2, in the actor's loss: keeps the residual
    # near BC (zero) where Q does not say otherwise (0: plain SAC).
    residual_penalty: float = 0.0

    flag_group: ClassVar[str] = "sac"
    tiny_settings: ClassVar[dict[str, Any]] = {
        "batch_size": 16,
        "prior_transitions": 32,
        "warmup_transitions": 16,
        "buffer_size": 256,
    }

    def __post_init__(self) -> None:
        super().__post_init__()
        self.require_at_least_one("batch_size", "num_qvalue_nets")
        if self.critic_warmup_updates < 0 or self.residual_penalty < 0:
            raise ValueError(
                f"--sac.critic_warmup_updates and --sac.residual_penalty must be >= 0, got {self.critic_warmup_updates}, "
                f"{self.residual_penalty}"
            )
        if self.collector_workers != 1:
            raise ValueError(
                "--sac.collector_workers must be 1: the off-policy residual completes each arm's transitions from its next "
                "step, in one process (multi-process collection is residual_ppo's)"
            )
        if not 0 <= self.prior_fraction < 1:
            raise ValueError(f"--sac.prior_fraction must lie in [0, 1), got {self.prior_fraction}")
        if self.prior_fraction > 0 and self.prior_transitions < 1:
            raise ValueError("--sac.prior_transitions must be >= 1 when --sac.prior_fraction > 0 (prior data in every batch)")
        if 0 < self.prior_fraction and not 1 <= self.prior_rows < self.batch_size:
            raise ValueError(
                f"--sac.batch_size {self.batch_size} with --sac.prior_fraction {self.prior_fraction} leaves no room for "
                "prior or online rows: raise the batch size"
            )
        if self.utd_ratio <= 0 or self.alpha_init <= 0 or self.alpha_lr <= 0 or not 0 < self.tau <= 1:
            raise ValueError(
                f"--sac.utd_ratio, alpha_init and alpha_lr must be > 0 and tau in (0, 1]; got {self.utd_ratio}, "
                f"{self.alpha_init}, {self.alpha_lr}, {self.tau}"
            )
        if self.buffer_size < self.num_envs * self.steps_per_env or self.warmup_transitions > self.buffer_size:
            raise ValueError(
                f"--sac.buffer_size ({self.buffer_size}) must hold one iteration's transitions "
                f"({self.num_envs * self.steps_per_env}) and the warm-up ({self.warmup_transitions})"
            )

    @property
    def prior_rows(self) -> int:
        """Rows of each minibatch drawn from the prior data."""
        return round(self.batch_size * self.prior_fraction)

    @property
    def spec(self) -> ResidualSpec:
        return dataclasses.replace(super().spec, tanh=True)


class ResidualSAC:
    """``SACLoss`` on the residual, its optimiser, target updates and the two replay buffers: the update side."""

    def __init__(self, actor: ResidualActor, config: ResidualSACConfig) -> None:
        self.config = config
        qvalue = make_residual_qvalue(ResidualQCritic(config.critic_hidden_dim, actor.spec.chunk_size))
        self.loss = SACLoss(
            make_residual_actor(actor),
            qvalue,
            num_qvalue_nets=config.num_qvalue_nets,
            loss_function="l2",
            alpha_init=config.alpha_init,
            action_spec=Bounded(-1.0, 1.0, (ACTION_DIM,)),
        )
        self.loss.set_keys(action=RESIDUAL_SAMPLE_KEY, log_prob=RESIDUAL_LOG_PROB_KEY, state_action_value=RESIDUAL_QVALUE_KEY)
        self.loss.make_value_estimator(gamma=config.gamma)
        self.target = SoftUpdate(self.loss, tau=config.tau)
        self.optimizer = torch.optim.Adam(
            [
                {"params": list(self.loss.actor_network_params.values(True, True)), "lr": config.lr},
                {"params": list(self.loss.qvalue_network_params.values(True, True)), "lr": config.critic_lr},
                {"params": [self.loss.log_alpha], "lr": config.alpha_lr},
            ]
        )
        online_rows = config.batch_size - (config.prior_rows if config.prior_fraction > 0 else 0)
        self.online = TensorDictReplayBuffer(storage=LazyTensorStorage(config.buffer_size), batch_size=online_rows)
        self.prior = None
        if config.prior_fraction > 0:
            self.prior = TensorDictReplayBuffer(storage=LazyTensorStorage(config.prior_transitions), batch_size=config.prior_rows)
        self.actor = actor
        self.transitions = ResidualTransitions(config.shaping_coef, config.gamma)
        self.owed_updates = 0.0
        self.updates_done = 0

    def __call__(self, batch: TensorDictBase) -> dict[str, float]:
        """Store ``batch``'s complete transitions, then the updates they buy (none before the warm-up); mean losses."""
        added = self.transitions(batch)
        self.online.extend(added)
        if len(self.online) < max(self.config.warmup_transitions, self.online.batch_size):
            return {"updates": 0}
        self.owed_updates += self.config.utd_ratio * added.numel()
        updates = int(self.owed_updates)
        self.owed_updates -= updates
        totals: dict[str, float] = {}
        for _ in range(updates):
            for name, value in self.update(self.sample()).items():
                totals[name] = totals.get(name, 0.0) + value
        return {"updates": updates, **{name: total / updates for name, total in totals.items()}}

    def sample(self) -> TensorDictBase:
        """One minibatch: online rows, then ``prior_rows`` prior ones."""
        online = self.online.sample()
        return online if self.prior is None else torch.cat([online, self.prior.sample()])

    def update(self, minibatch: TensorDictBase) -> dict[str, float]:
        """One gradient step on the critics and (after the critic warm-up) actor, its correction penalty and the
        temperature, then the target critics' Polyak step."""
        losses = self.loss(minibatch.exclude("index"))
        loss = losses["loss_qvalue"]
        if self.updates_done >= self.config.critic_warmup_updates:
            loss = loss + losses["loss_actor"] + losses["loss_alpha"]
            if self.config.residual_penalty > 0:
                loc, _ = self.actor(*[minibatch.get(key) for key in RESIDUAL_INPUT_KEYS])
                loss = loss + self.config.residual_penalty * loc.tanh().pow(2).mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite SAC loss {loss.item()}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.grad_clip is not None:
            parameters = [p for group in self.optimizer.param_groups for p in group["params"]]
            torch.nn.utils.clip_grad_norm_(parameters, self.config.grad_clip)
        self.optimizer.step()
        self.target.step()
        self.updates_done += 1
        return {name: float(losses[name].detach()) for name in ("loss_actor", "loss_qvalue", "alpha", "entropy")}

    def state_dict(self) -> dict[str, Any]:
        state = {
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "online_buffer": self.online.state_dict(),
            "owed_updates": self.owed_updates,
            "updates_done": self.updates_done,
        }
        return state if self.prior is None else {**state, "prior_buffer": self.prior.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.online.load_state_dict(state["online_buffer"])
        self.owed_updates = state["owed_updates"]
        self.updates_done = state["updates_done"]
        if self.prior is not None:
            self.prior.load_state_dict(state["prior_buffer"])


def train_residual_sac(
    policy: HealthConditionedVLA, config: ResidualSACConfig, output_dir: str | os.PathLike, logger_type: str = "csv"
) -> ResidualResult:
    """Train a residual with SAC and prior expert data on the frozen ``policy``; resumes from ``output_dir/latest``.

    A fresh run first records ``prior_transitions`` expert transitions (printed: their episodes'
    success); a resumed one reads them from the checkpoint.
    """
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    policy.eval().requires_grad_(False)
    actor = ResidualActor(config.spec)
    sac = ResidualSAC(actor, config)
    prior_stats: dict[str, float] = {}

    def load_state(state: dict[str, Any]) -> None:
        sac.load_state_dict(state)
        prior_stats.update(state["prior_stats"])

    def make_collector(iteration: int) -> Collector:
        if iteration == 0 and sac.prior is not None:
            prior, stats = record_prior_transitions(policy, config, config.prior_transitions)
            sac.prior.extend(prior)
            prior_stats.update(stats)
            print(
                f"prior data: {len(sac.prior)} expert transitions, {stats['episodes']} episodes ended, "
                f"{stats['success_rate']:.0%} successful"
            )
        return make_residual_collector(config, policy, actor, iteration)

    algorithm = ResidualAlgorithm(
        name="residual_sac",
        actor=actor,
        modules={ACTOR_FILE: actor},
        update=sac,
        state=lambda: {**sac.state_dict(), "prior_stats": dict(prior_stats)},
        load_state=load_state,
    )
    return run_residual_training(policy, config, output_dir, algorithm, make_collector, logger_type)
