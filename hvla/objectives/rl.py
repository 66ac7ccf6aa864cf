"""On-policy refinement of a health-conditioned policy: PPO (GAE) or GRPO-style group advantages.

One RL decision is one 8-step action chunk, executed open-loop by torchrl's ``MultiAction``
(the way the policy was trained and is evaluated): the policy queries once per chunk, so one
forward pass gives one transition, the horizon shrinks from 220 steps to 28 decisions, and the
likelihood ratio is that of the chunk the policy actually chose. The chunk's reward is the sum of
its steps' sparse rewards, i.e. its success (:func:`set_chunk_reward`: ``MultiAction`` itself
loses the reward of a chunk that succeeds before its last action).

Pieces (explicit TensorDict keys, composable):

- :func:`make_chunk_actor`: the policy, then :class:`ChunkGaussian` (mean: the flattened
  normalised chunk ``NORMALIZED_CHUNK_KEY`` [.., 56]; a learned state-independent log-std per
  action dim), sampled at ``SAMPLED_CHUNK_KEY`` with its log-prob at ``SAMPLE_LOG_PROB_KEY``;
  :func:`make_exploration_policy` adds the env-unit chunk ``("vla_action", "chunk")``.
- :class:`ValueHead` (:func:`make_value_operator`): an asymmetric critic on the proprio state,
  health, task and privileged simulator state (:class:`PrivilegedState`); training only.
- :class:`EpisodeStarts`: random task, init state and health (a ``RandomHealth``) per episode,
  each start repeated ``repeats`` times in a row (the rollouts of one GRPO group).
- :func:`set_chunk_reward`, :func:`add_potential_shaping` (optional, off by default), :func:`add_group_key`,
  :func:`group_advantage` (``MCAdvantage``), :func:`make_ppo_loss` (``ClipPPOLoss``).
- :func:`refine`: the loop (``Collector`` of whole episodes -> advantage -> PPO epochs), with
  checkpoints and resume, a torchrl logger and a learning-curve PNG.

Layout of ``output_dir``: ``checkpoints/iter-XXXXXX/`` (policy, ``rl_heads.safetensors``,
``trainer_state.pt``), ``latest`` (name of the newest checkpoint, replaced atomically),
``model/`` (the refined policy), ``logs/``, ``learning_curve.png``.
"""

import dataclasses
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from tensordict.nn import (  # noqa: E402
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictSequential,
)
from torch import nn  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.data import Unbounded  # noqa: E402
from torchrl.envs import Compose, EnvBase, MultiAction, ParallelEnv, SuccessReward, Transform, TransformedEnv  # noqa: E402
from torchrl.envs.utils import ExplorationType  # noqa: E402
from torchrl.modules import IndependentNormal, ValueOperator  # noqa: E402
from torchrl.objectives import ClipPPOLoss  # noqa: E402
from torchrl.objectives.llm import MCAdvantage  # noqa: E402
from torchrl.objectives.value import GAE  # noqa: E402
from torchrl.record.loggers import get_logger  # noqa: E402
from tqdm import tqdm  # noqa: E402

from hvla.envs import INIT_STATES_PER_TASK, NUM_TASKS, DegradedArmEnv, HealthSampler, RandomHealth  # noqa: E402
from hvla.envs.sim import TARGET_BOWL  # noqa: E402
from hvla.health import NUM_JOINTS  # noqa: E402
from hvla.keys import ACTION_CHUNK_KEY, ACTION_DIM, CHUNK_SIZE, HEALTH_KEY, STATE_DIM, STATE_KEY  # noqa: E402
from hvla.modules import NORMALIZED_CHUNK_KEY, PAPER_TRAINABLE_GROUPS, HealthConditionedVLA  # noqa: E402
from hvla.training import (  # noqa: E402
    TRAINER_STATE,
    check_same_settings,
    latest_checkpoint,
    load_policy_weights,
    publish_checkpoint,
)

LOC_KEY = ("rl", "loc")
SCALE_KEY = ("rl", "scale")
#: The sampled chunk in normalised action space, flattened: [.., CHUNK_SIZE * ACTION_DIM].
SAMPLED_CHUNK_KEY = ("rl", "normalized_chunk")
SAMPLE_LOG_PROB_KEY = ("rl", "normalized_chunk_log_prob")
VALUE_KEY = "state_value"
#: [.., 7]: target bowl xyz, plate xyz (world, metres), episode progress (elapsed / limit).
PRIVILEGED_STATE_KEY = ("privileged", "state")
PRIVILEGED_STATE_DIM = 7
#: GRPO group identifier: (task_id, init_state_id, health...) of the episode's first decision.
GROUP_KEY = ("rl", "episode_start")
#: Training init states; the later ones (40..49) are left for evaluation.
TRAIN_INIT_STATES: tuple[int, ...] = tuple(range(40))
HEADS_FILE = "rl_heads.safetensors"


# -- policy: a Gaussian over the chunk around the BC mean ------------------------------------
class ChunkGaussian(nn.Module):
    """(normalised chunk [.., C, A]) -> (loc [.., C*A], scale [.., C*A]), scale = exp(log_std) per action dim."""

    def __init__(self, chunk_size: int = CHUNK_SIZE, action_dim: int = ACTION_DIM, init_std: float = 0.1) -> None:
        super().__init__()
        self.chunk_size = chunk_size
        self.log_std = nn.Parameter(torch.full((action_dim,), math.log(init_std)))

    def forward(self, normalized_chunk: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = normalized_chunk.flatten(-2)
        return loc, self.log_std.exp().repeat(self.chunk_size).expand_as(loc)


def make_chunk_actor(policy: HealthConditionedVLA, gaussian: ChunkGaussian) -> ProbabilisticTensorDictSequential:
    """policy -> ChunkGaussian -> ``IndependentNormal`` over the flattened chunk (``ClipPPOLoss``'s actor).

    Its deterministic output (``ExplorationType.DETERMINISTIC``) is the policy's own chunk.
    """
    return ProbabilisticTensorDictSequential(
        policy,
        TensorDictModule(gaussian, in_keys=[NORMALIZED_CHUNK_KEY], out_keys=[LOC_KEY, SCALE_KEY]),
        ProbabilisticTensorDictModule(
            in_keys={"loc": LOC_KEY, "scale": SCALE_KEY},
            out_keys=[SAMPLED_CHUNK_KEY],
            distribution_class=IndependentNormal,
            return_log_prob=True,
            log_prob_key=SAMPLE_LOG_PROB_KEY,
        ),
    )


class _ToEnvChunk(nn.Module):
    """Flattened normalised chunk -> env-unit chunk [.., C, A] with the policy's own statistics."""

    def __init__(self, policy: HealthConditionedVLA) -> None:
        super().__init__()
        self.unnormalize = policy.stage("unnormalize_action")
        self.chunk_shape = (policy.config.head.chunk_size, policy.config.head.action_dim)

    def forward(self, sampled: torch.Tensor) -> torch.Tensor:
        return self.unnormalize(sampled.unflatten(-1, self.chunk_shape))


def make_exploration_policy(actor: ProbabilisticTensorDictSequential, policy: HealthConditionedVLA) -> TensorDictSequential:
    """The collector's policy: ``actor`` then the sampled chunk in env units at ``("vla_action", "chunk")``."""
    return TensorDictSequential(
        actor, TensorDictModule(_ToEnvChunk(policy), in_keys=[SAMPLED_CHUNK_KEY], out_keys=[ACTION_CHUNK_KEY])
    )


# -- critic ---------------------------------------------------------------------------------
class ValueHead(nn.Module):
    """V(state, health, privileged state, task one-hot): a two-layer MLP (an asymmetric critic).

    It sees the simulator's object positions and the episode progress, which the policy does
    not; it is used in training only, so the refined policy needs neither.
    """

    def __init__(self, hidden_dim: int = 128) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(STATE_DIM + NUM_JOINTS + PRIVILEGED_STATE_DIM + NUM_TASKS, hidden_dim),
            nn.Tanh(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.Tanh(),
            nn.Linear(hidden_dim, 1),
        )

    def forward(self, state: torch.Tensor, health: torch.Tensor, privileged: torch.Tensor, task_id: torch.Tensor) -> torch.Tensor:
        task = nn.functional.one_hot(task_id.long(), NUM_TASKS).to(state.dtype)
        return self.mlp(torch.cat([state, health, privileged, task], dim=-1))


def make_value_operator(value_head: ValueHead) -> ValueOperator:
    return ValueOperator(value_head, in_keys=[STATE_KEY, HEALTH_KEY, PRIVILEGED_STATE_KEY, "task_id"], out_keys=[VALUE_KEY])


# -- env ------------------------------------------------------------------------------------
class EpisodeStarts(Transform):
    """Picks each episode at reset: a random task and init state, health from ``health``.

    Each start is used ``repeats`` times in a row (the rollouts of one GRPO group); it is written
    as ``task_id``, ``init_state_id`` and ``health`` into the reset TensorDict.
    """

    def __init__(
        self,
        health: HealthSampler,
        repeats: int = 1,
        tasks: Sequence[int] = tuple(range(NUM_TASKS)),
        init_states: Sequence[int] = TRAIN_INIT_STATES,
        seed: int | Sequence[int] | None = None,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        if repeats < 1:
            raise ValueError(f"repeats must be >= 1, got {repeats}")
        if not tasks or not init_states or not all(0 <= s < INIT_STATES_PER_TASK for s in init_states):
            raise ValueError(f"tasks and init states must be non-empty, init states in 0..{INIT_STATES_PER_TASK - 1}")
        self.health, self.repeats = health, repeats
        self.tasks, self.init_states = tuple(tasks), tuple(init_states)
        self.rng = np.random.default_rng(seed)
        self._start: TensorDict | None = None
        self._uses_left = 0

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        if self._uses_left == 0:
            self._start = TensorDict(
                task_id=torch.tensor(int(self.rng.choice(self.tasks))),
                init_state_id=torch.tensor(int(self.rng.choice(self.init_states))),
                health=torch.as_tensor(self.health.sample(), dtype=torch.float32),
            )
            self._uses_left = self.repeats
        self._uses_left -= 1
        tensordict = TensorDict() if tensordict is None else tensordict
        return tensordict.update(self._start.clone())


class PrivilegedState(Transform):
    """Writes ``PRIVILEGED_STATE_KEY`` from the base env's simulation (for the critic and the shaping)."""

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[PRIVILEGED_STATE_KEY])

    def _read(self) -> torch.Tensor:
        env: DegradedArmEnv = self.parent.base_env
        data = env.sim.data
        progress = env.elapsed_steps / env.max_episode_steps
        return torch.tensor([*data.body(TARGET_BOWL).xpos, *data.body("plate").xpos, progress], dtype=torch.float32)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.set(PRIVILEGED_STATE_KEY, self._read())

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.set(PRIVILEGED_STATE_KEY, self._read())

    def transform_observation_spec(self, observation_spec):
        observation_spec[PRIVILEGED_STATE_KEY] = Unbounded((PRIVILEGED_STATE_DIM,), dtype=torch.float32)
        return observation_spec


# -- configuration --------------------------------------------------------------------------
@dataclass
class RefineConfig:
    """Settings of :func:`refine`. Defaults are the CPU run; ``tiny()`` is a smoke test."""

    iterations: int = 200
    #: Whole episodes collected per iteration (a multiple of ``group_size`` for ``"group"``).
    episodes_per_iteration: int = 16
    #: ``"group"``: GRPO-style, (R - mean) / std of the episode returns of ``group_size`` rollouts
    #: from one (task, init state, health); ``"gae"``: GAE(gamma, lmbda) with the value head.
    advantage: Literal["group", "gae"] = "group"
    group_size: int = 4
    #: Skip groups that all failed or all succeeded (zero advantage everywhere).
    drop_uniform_groups: bool = True
    gamma: float = 0.99
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    ppo_epochs: int = 4
    minibatch_size: int = 32
    lr: float = 1e-4
    critic_lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float | None = 1.0
    init_std: float = 0.1
    entropy_coeff: float = 0.0
    value_hidden_dim: int = 128
    #: Coefficient c of the potential-based shaping c (gamma phi(s') - phi(s)), phi = -|bowl - plate| (m);
    #: ``"gae"`` only: group advantages would normalise return differences as small as physics noise to +-1.
    shaping_coef: float = 0.0
    #: Health per episode: ``RandomHealth(num_degraded, weakness, continuous=True, healthy_probability)``.
    num_degraded: tuple[int, ...] = (1, 2)
    weakness: tuple[float, float] = (0.2, 0.95)
    healthy_probability: float = 0.1
    max_episode_steps: int = 220
    num_envs: int = 1
    seed: int = 0
    checkpoint_every: int = 10

    def __post_init__(self) -> None:
        if self.advantage not in ("group", "gae"):
            raise ValueError(f"advantage must be 'group' or 'gae', got {self.advantage!r}")
        if self.advantage == "group" and (self.group_size < 2 or self.episodes_per_iteration % self.group_size):
            raise ValueError(
                f"group advantages need group_size >= 2 dividing episodes_per_iteration, got "
                f"{self.group_size} and {self.episodes_per_iteration}"
            )
        if self.advantage == "group" and self.shaping_coef != 0:
            raise ValueError("shaping_coef needs advantage='gae' (group advantages take the sparse success only)")

    @classmethod
    def tiny(cls, **overrides) -> "RefineConfig":
        """Two iterations of four 16-step episodes: checks the pipeline in seconds."""
        values = dict(iterations=2, episodes_per_iteration=4, group_size=2, max_episode_steps=16, ppo_epochs=2, minibatch_size=4)
        return cls(**{**values, **overrides})


@dataclass(frozen=True, eq=False)
class RefineEnvFactory:
    """Builds one refinement env (picklable, for ``ParallelEnv`` workers)."""

    config: RefineConfig
    image_size: int
    seed: tuple[int, ...]
    #: The policy's chunk size: cameras render only at the steps where the policy looks.
    chunk_size: int = CHUNK_SIZE

    def __call__(self) -> TransformedEnv:
        config = self.config
        health = RandomHealth(
            config.num_degraded,
            config.weakness,
            continuous=True,
            healthy_probability=config.healthy_probability,
            seed=[*self.seed, 0],
        )
        repeats = config.group_size if config.advantage == "group" else 1
        env = DegradedArmEnv(
            image_size=self.image_size, max_episode_steps=config.max_episode_steps, render_every=self.chunk_size
        )
        return TransformedEnv(
            env,
            # PrivilegedState goes before MultiAction: transforms after it skip the chunk an episode ends in.
            Compose(EpisodeStarts(health, repeats, seed=[*self.seed, 1]), PrivilegedState(), MultiAction.from_vla(stack_rewards=False)),
        )


def make_refine_env(config: RefineConfig, image_size: int, seed: Sequence[int], chunk_size: int = CHUNK_SIZE) -> EnvBase:
    """``config.num_envs`` chunk-level envs (a ``ParallelEnv`` when more than one), each with its own starts.

    The chunk is executed open-loop, so the policy only sees the frames after a chunk's last
    step: the cameras render there (``render_every=chunk_size``) and nowhere else.
    """
    factories = [RefineEnvFactory(config, image_size, (*seed, worker), chunk_size) for worker in range(config.num_envs)]
    return factories[0]() if config.num_envs == 1 else ParallelEnv(config.num_envs, factories)


# -- rewards, advantages and loss -----------------------------------------------------------
def set_chunk_reward(batch: TensorDictBase) -> TensorDictBase:
    """The chunk's reward is its success (the env's sparse reward, 1.0 on the success step).

    Needed because ``MultiAction(stack_rewards=False)`` in torchrl 0.14.1 reports reward 0 for a
    chunk whose episode ends before its last action, while ``success`` and ``done`` are right.
    """
    return SuccessReward(("next", "success"), ("next", "reward"))(batch)


def add_potential_shaping(batch: TensorDictBase, coef: float, gamma: float) -> TensorDictBase:
    """reward += coef * (gamma * phi(s') - phi(s)), phi = -distance(target bowl, plate); phi = 0 after success.

    Potential-based (Ng et al., 1999), so it leaves the optimal policy unchanged; a no-op for coef 0.
    """
    if coef == 0:
        return batch

    def potential(privileged: torch.Tensor) -> torch.Tensor:
        return -(privileged[..., 0:3] - privileged[..., 3:6]).norm(dim=-1, keepdim=True)

    terminated = batch.get(("next", "terminated")).to(torch.float32)
    shaping = gamma * (1 - terminated) * potential(batch.get(("next", *PRIVILEGED_STATE_KEY))) - potential(
        batch.get(PRIVILEGED_STATE_KEY)
    )
    batch.set(("next", "reward"), batch.get(("next", "reward")) + coef * shaping)
    return batch


def add_group_key(batch: TensorDictBase) -> TensorDictBase:
    """``GROUP_KEY`` = (task_id, init_state_id, health): rollouts of one start share it."""
    start = torch.cat(
        [batch.get("task_id").unsqueeze(-1).float(), batch.get("init_state_id").unsqueeze(-1).float(), batch.get("health")], -1
    )
    return batch.set(GROUP_KEY, start)


def group_advantage(group_size: int, drop_uniform_groups: bool = False) -> MCAdvantage:
    """``MCAdvantage`` over episode returns, grouped by ``GROUP_KEY``: (R_i - mean) / std within each group.

    ``inv(batch)`` takes whole episodes and returns those of completed groups (others wait in its
    queues). ``drop_uniform_groups`` drops groups whose 0/1 successes are all equal (DAPO's dynamic
    sampling): their advantages are all zero, so training on them only costs time.
    """
    bounds = (0.0, 1.0) if drop_uniform_groups else None
    return MCAdvantage(group_size, prompt_key=GROUP_KEY, trajectory_return="sum", keep_return_bounds=bounds)


def make_ppo_loss(actor: ProbabilisticTensorDictSequential, critic: ValueOperator | None, config: RefineConfig) -> ClipPPOLoss:
    """``ClipPPOLoss`` on the flattened chunk; the critic term only with a critic (``"gae"``)."""
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=config.clip_epsilon,
        entropy_bonus=True,
        entropy_coeff=config.entropy_coeff,
        critic_coeff=1.0 if critic is not None else None,
        normalize_advantage=critic is not None,
        functional=False,
    )
    loss.set_keys(action=SAMPLED_CHUNK_KEY, sample_log_prob=SAMPLE_LOG_PROB_KEY, value=VALUE_KEY)
    return loss


# -- the loop -------------------------------------------------------------------------------
class RLHeads(nn.Module):
    """The RL-specific trainable modules: the chunk Gaussian's log-std and (``"gae"`` only) the value head."""

    def __init__(self, config: RefineConfig, policy: HealthConditionedVLA) -> None:
        super().__init__()
        head = policy.config.head
        self.gaussian = ChunkGaussian(head.chunk_size, head.action_dim, config.init_std)
        self.value = ValueHead(config.value_hidden_dim) if config.advantage == "gae" else None


@dataclass
class RefineResult:
    iterations: int
    model_dir: Path
    history: list[dict[str, float]]


def refine(
    policy: HealthConditionedVLA,
    config: RefineConfig,
    output_dir: str | os.PathLike,
    trainable: Sequence[str] = PAPER_TRAINABLE_GROUPS,
    logger_type: str = "csv",
) -> RefineResult:
    """Refine ``policy`` on-policy under random health; resumes from ``output_dir/latest`` when it exists.

    Only the ``trainable`` parameter groups of the policy (default: Health Projector and action
    queries) and the RL heads train. The policy stays in eval mode throughout, so the Gaussian
    is the only randomness and the PPO ratio compares like with like. A resumed run restores
    weights, heads, optimiser, RNG and history, and starts fresh episodes (seeded by the
    iteration); incomplete GRPO groups of the interrupted run are dropped.
    """
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    policy.eval()
    policy.set_trainable(trainable)
    heads = RLHeads(config, policy)
    actor = make_chunk_actor(policy, heads.gaussian)
    critic = make_value_operator(heads.value) if heads.value is not None else None
    loss_module = make_ppo_loss(actor, critic, config)
    groups = [
        {"params": [p for p in policy.parameters() if p.requires_grad], "lr": config.lr},
        {"params": list(heads.gaussian.parameters()), "lr": config.lr},
    ]
    if critic is not None:
        groups.append({"params": list(heads.value.parameters()), "lr": config.critic_lr})
    optimizer = torch.optim.AdamW(groups, weight_decay=config.weight_decay)
    parameters = [p for group in groups for p in group["params"]]
    history: list[dict[str, float]] = []
    iteration = _resume(output_dir, policy, heads, optimizer, config, history)
    advantage = (
        GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=critic, average_gae=False)
        if critic is not None
        else group_advantage(config.group_size, config.drop_uniform_groups)
    )

    env = make_refine_env(config, policy.config.backbone.image_size, (config.seed, iteration), policy.config.head.chunk_size)
    collector = Collector(
        env,
        make_exploration_policy(actor, policy),
        frames_per_batch=config.num_envs,
        total_frames=-1,
        trajs_per_batch=config.episodes_per_iteration,
        traj_format="cat",
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,
    )
    logger = get_logger(logger_type, logger_name=str(output_dir / "logs"), experiment_name="rl_refine")
    progress = tqdm(total=config.iterations, initial=iteration, desc="refining", unit="iter")
    batches = iter(collector)
    try:
        while iteration < config.iterations:
            started = time.perf_counter()
            batch = set_chunk_reward(next(batches))
            collected = time.perf_counter()
            record = _episode_stats(batch, config.max_episode_steps)
            record.update(_update(batch, advantage, loss_module, optimizer, parameters, config))
            iteration += 1
            record.update(
                iteration=iteration,
                log_std=float(heads.gaussian.log_std.detach().mean()),
                collect_s=collected - started,
                update_s=time.perf_counter() - collected,
            )
            record["env_steps_per_s"] = record["env_steps"] / record["collect_s"]
            history.append(record)
            for name, value in record.items():
                if name != "iteration":
                    logger.log_scalar(name, value, step=iteration)
            progress.update()
            progress.set_postfix(success=f"{record['success_rate']:.0%}", loss=f"{record['loss']:.4f}")
            if iteration % config.checkpoint_every == 0 or iteration == config.iterations:
                _save_checkpoint(output_dir, policy, heads, optimizer, config, iteration, history)
    finally:
        progress.close()
        collector.shutdown()
    model_dir = output_dir / "model"
    policy.save_pretrained(model_dir)
    plot_learning_curve(history, output_dir / "learning_curve.png")
    return RefineResult(iteration, model_dir, history)


def _episode_stats(batch: TensorDictBase, max_episode_steps: int) -> dict[str, float]:
    """Counts over the batch's whole episodes (the exploring policy's success, not an evaluation)."""
    episodes = int(batch.get(("next", "done")).sum())
    decisions = batch.numel()
    return {
        "episodes": episodes,
        "decisions": decisions,
        "env_steps": _env_steps(batch, max_episode_steps),
        "success_rate": float(batch.get(("next", "success")).sum()) / episodes,
    }


def _env_steps(batch: TensorDictBase, max_episode_steps: int) -> int:
    """Env steps behind the decisions (a chunk ends early with its episode), from the privileged progress."""
    before = batch.get(PRIVILEGED_STATE_KEY)[..., -1]
    after = batch.get(("next", *PRIVILEGED_STATE_KEY))[..., -1]
    return int(torch.round((after - before) * max_episode_steps).sum())


def _update(batch, advantage, loss_module, optimizer, parameters, config) -> dict[str, float]:
    """Advantages, then ``ppo_epochs`` passes of shuffled minibatches; returns mean loss terms."""
    add_potential_shaping(batch, config.shaping_coef, config.gamma)
    with torch.no_grad():
        if isinstance(advantage, MCAdvantage):
            batch = advantage.inv(add_group_key(batch))
        else:
            batch = advantage(batch)
    totals: dict[str, float] = {}
    steps = 0
    if batch is not None:
        for _ in range(config.ppo_epochs):
            for indices in torch.randperm(batch.numel()).tensor_split(max(1, batch.numel() // config.minibatch_size)):
                losses = loss_module(batch[indices])
                loss = sum(value for name, value in losses.items() if name.startswith("loss_"))
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"non-finite PPO loss {loss.item()}")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if config.grad_clip is not None:
                    torch.nn.utils.clip_grad_norm_(parameters, config.grad_clip)
                optimizer.step()
                steps += 1
                for name in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction"):
                    if name in losses.keys():
                        totals[name] = totals.get(name, 0.0) + float(losses[name].detach().mean())
                totals["loss"] = totals.get("loss", 0.0) + float(loss.detach())
    out = {name: value / steps for name, value in totals.items()} if steps else {"loss": math.nan}
    out["trained_decisions"] = 0 if batch is None else batch.numel()
    return out


# -- checkpoints and the learning curve -----------------------------------------------------
def _save_checkpoint(output_dir: Path, policy, heads: RLHeads, optimizer, config: RefineConfig, iteration: int, history) -> None:
    def write(directory: Path) -> None:
        policy.save_pretrained(directory)
        save_file({k: v.detach().contiguous() for k, v in heads.state_dict().items()}, directory / HEADS_FILE)
        state = {
            "iteration": iteration,
            "config": dataclasses.asdict(config),
            "optimizer": optimizer.state_dict(),
            "rng": torch.get_rng_state(),
            "history": history,
        }
        torch.save(state, directory / TRAINER_STATE)

    publish_checkpoint(output_dir, f"iter-{iteration:06d}", write)


def _resume(output_dir: Path, policy, heads: RLHeads, optimizer, config: RefineConfig, history) -> int:
    """Load the latest checkpoint into the given objects; returns its iteration (0 when there is none)."""
    checkpoint = latest_checkpoint(output_dir)
    if checkpoint is None:
        return 0
    state = torch.load(checkpoint / TRAINER_STATE, weights_only=False)
    check_same_settings(
        output_dir, state["config"], dataclasses.asdict(config), free=("iterations", "num_envs", "checkpoint_every")
    )
    load_policy_weights(policy, checkpoint)
    heads.load_state_dict(load_file(checkpoint / HEADS_FILE))
    optimizer.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["rng"])
    history.extend(state["history"])
    print(f"resuming {output_dir} from iteration {state['iteration']}")
    return int(state["iteration"])


def plot_learning_curve(history: list[dict[str, float]], path: Path) -> None:
    """Success rate of the exploring policy and the PPO loss, per iteration, as a PNG."""
    if not history:
        return
    iterations = [record["iteration"] for record in history]
    figure, (success, loss) = plt.subplots(1, 2, figsize=(10, 3.5))
    success.plot(iterations, [100 * record["success_rate"] for record in history], marker=".")
    success.set_xlabel("iteration")
    success.set_ylabel("training success rate (%)")
    success.set_ylim(-2, 102)
    for name in ("loss", "loss_objective", "loss_critic"):
        values = [record.get(name, math.nan) for record in history]
        if not all(math.isnan(v) for v in values):
            loss.plot(iterations, values, marker=".", label=name)
    loss.set_xlabel("iteration")
    loss.set_ylabel("PPO loss (mean over minibatches)")
    if loss.lines:
        loss.legend()
    else:
        loss.set_title("no update yet: every group was uniform", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
