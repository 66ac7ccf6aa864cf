"""The behaviour-cloning trainer shared by ``recipes/pretrain.py`` and ``recipes/bc_finetune.py``.

Deterministic and resumable: batch ``k`` is a pure function of (seed, k), and a checkpoint holds
the weights, the optimiser and scheduler state, the RNG state, the loss history and, with
``ema_decay``, the weights' moving average (:mod:`hvla.trainers.averaging`), so a killed
run resumed from its last checkpoint ends where an uninterrupted one would. Checkpoints are
published atomically by ``hvla.trainers.checkpointing``.

Under ``torchrun`` (``hvla.distributed``) each process reads a disjoint shard of every global
batch, DDP averages the gradients, and the weights end as one process's would with the same
``batch_size``; rank 0 alone logs and writes checkpoints and the final model.

Layout of ``output_dir``: ``checkpoints/step-XXXXXXX/`` (model + ``trainer_state.pt``),
``latest`` (name of the newest checkpoint), ``model/`` (the final model: the average with ``ema_decay``), ``logs/`` (TorchRL
logger, CSV by default), ``loss_curve.png``.
"""

import contextlib
import dataclasses
import math
import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.utils.constants import ACTION, OBS_STATE
from torch.utils.data import Dataset, Sampler, Subset
from torchrl.record.loggers import get_logger
from tqdm import tqdm

from hvla.data import (
    batch_to_tensordict,
    dataset_parts,
    hold_out_episodes,
    keep_data_in_memory,
    make_dataloader,
    read_episode_metadata,
)
from hvla.data.features import CAMERA_FEATURES, META_SUCCESS
from hvla.devices import autocast, check_device_flags, cpu_copy, resolve_device
from hvla.distributed import (
    World,
    barrier,
    check_launch,
    current_world,
    data_parallel,
    gather_objects,
    global_batch_loss,
    gradient_sync,
    mean_over_ranks,
)
from hvla.evaluation.plots import plot_loss_curve
from hvla.keys import ACTION_IS_PAD_KEY
from hvla.modules import HealthConditionedVLA
from hvla.objectives import add_bc_targets, chunk_bc_loss
from hvla.trainers.averaging import ParameterEMA
from hvla.trainers.checkpointing import check_same_settings, load_checkpoint, save_checkpoint


@dataclass
class TrainConfig:
    """Optimisation settings of :func:`train`; ``paper()`` is the paper's fine-tuning recipe.

    Every field is checked on construction, so a bad value fails before any data is read.
    """

    # Optimiser steps.
    steps: int = 2000
    # Frames per micro-batch, over all processes (under torchrun each reads batch_size / processes of them).
    batch_size: int = 32
    # Micro-batches per optimiser step (the effective batch is batch_size x grad_accumulation).
    grad_accumulation: int = 1
    # Peak learning rate (AdamW).
    lr: float = 3e-4
    # AdamW weight decay.
    weight_decay: float = 0.01
    # Linear warm-up steps.
    warmup_steps: int = 100
    # The learning rate is multiplied by decay_factor from this optimiser step on (null: never).
    decay_step: int | None = None
    # Learning-rate factor from decay_step on, in (0, 1].
    decay_factor: float = 0.1
    # Save (and validate) an exponential moving average of the trained weights with this decay, warmed up as
    # (1 + n) / (10 + n) over the first updates (null: the last weights). Checkpoints keep both.
    ema_decay: float | None = None
    # Gradient-norm clip (null: none).
    grad_clip: float | None = 1.0
    # Clip normalised action targets to [-1, 1] (BOUNDS_Q99). Off for fine-tuning a frozen head's
    # statistics on degraded data: compensating a weak joint takes larger commands than the
    # healthy data that made those statistics ever used, and a clipped target cannot teach them.
    clip_action_targets: bool = True
    # Seed of the weights' initialisation and of the batch order (process r draws its training noise from seed + r).
    seed: int = 0
    # DataLoader worker processes.
    num_workers: int = 2
    # Hold the data in memory, its camera frames decoded once, instead of reading the videos at every item (the same
    # items, several times faster on a CPU): true, false, or null: when it fits in memory.
    data_in_memory: bool | None = None
    # Log the loss every this many steps.
    log_every: int = 20
    # Whole episodes of the data held out of training for a validation loss (0: none; drawn with seed).
    validation_episodes: int = 0
    # Compute the validation loss before training and every this many steps (with validation_episodes).
    validate_every: int = 200
    # Validation frames the loss averages over: a fixed draw from the held-out episodes (all if fewer).
    validation_frames: int = 512
    # Publish a resumable checkpoint every this many steps.
    checkpoint_every: int = 200
    # Where the model trains: auto (cuda, else mps, else cpu), cpu, cuda, cuda:<index> or mps (data stays on the CPU).
    device: str = "auto"
    # fp32, or bf16 autocast of the forward pass and the loss (weights, optimiser state and checkpoints stay fp32).
    precision: str = "fp32"

    def __post_init__(self) -> None:
        for name in (
            "steps",
            "batch_size",
            "grad_accumulation",
            "log_every",
            "checkpoint_every",
            "validate_every",
            "validation_frames",
        ):
            _require(getattr(self, name) >= 1, f"--train.{name} must be >= 1, got {getattr(self, name)}")
        _require(self.lr > 0, f"--train.lr must be > 0, got {self.lr}")
        _require(self.weight_decay >= 0, f"--train.weight_decay must be >= 0, got {self.weight_decay}")
        _require(self.warmup_steps >= 0, f"--train.warmup_steps must be >= 0, got {self.warmup_steps}")
        _require(
            self.decay_step is None or self.decay_step >= 0, f"--train.decay_step must be >= 0 or null, got {self.decay_step}"
        )
        _require(0 < self.decay_factor <= 1, f"--train.decay_factor must lie in (0, 1], got {self.decay_factor}")
        _require(
            self.ema_decay is None or 0 < self.ema_decay < 1, f"--train.ema_decay must lie in (0, 1) or be null, got {self.ema_decay}"
        )
        _require(self.validation_episodes >= 0, f"--train.validation_episodes must be >= 0, got {self.validation_episodes}")
        _require(self.num_workers >= 0, f"--train.num_workers must be >= 0, got {self.num_workers}")
        _require(self.grad_clip is None or self.grad_clip > 0, f"--train.grad_clip must be > 0 or null, got {self.grad_clip}")
        check_launch(self.device, self.batch_size, "train.")
        check_device_flags(self.device, self.precision, "train.")

    @classmethod
    def paper(cls) -> "TrainConfig":
        """AdamW 2e-4, 500 warm-up steps, x0.1 at 10K, 15K steps, batch 8 x 2 accumulation, clip 1.0."""
        return cls(steps=15_000, batch_size=8, grad_accumulation=2, lr=2e-4, warmup_steps=500, decay_step=10_000)

    def learning_rate_factor(self, step: int) -> float:
        warmup = min(1.0, (step + 1) / self.warmup_steps) if self.warmup_steps > 0 else 1.0
        decay = self.decay_factor if self.decay_step is not None and step >= self.decay_step else 1.0
        return warmup * decay


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


class StepBatchSampler(Sampler[list[int]]):
    """Batches of a fresh permutation per epoch; batch ``k`` depends only on (seed, k), so it can start anywhere.

    With ``num_shards`` > 1 it yields shard ``shard`` of each batch (its contiguous
    ``batch_size / num_shards`` indices): the shards of all processes together are the batch.
    """

    def __init__(
        self, num_items: int, batch_size: int, seed: int, start: int, stop: int, shard: int = 0, num_shards: int = 1
    ) -> None:
        if num_items < batch_size:
            raise ValueError(f"the dataset has {num_items} frames, fewer than one batch of {batch_size}")
        if batch_size % num_shards or not 0 <= shard < num_shards:
            raise ValueError(f"a batch of {batch_size} does not split into shard {shard} of {num_shards} equal shards")
        self.num_items, self.batch_size, self.seed = num_items, batch_size, seed
        self.start, self.stop = start, stop
        self.per_epoch = num_items // batch_size
        self.shard_size = batch_size // num_shards
        self.shard_offset = shard * self.shard_size

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def __iter__(self) -> Iterator[list[int]]:
        epoch, permutation = None, None
        for index in range(self.start, self.stop):
            if index // self.per_epoch != epoch:
                epoch = index // self.per_epoch
                permutation = torch.randperm(self.num_items, generator=torch.Generator().manual_seed(self.seed + epoch))
            offset = (index % self.per_epoch) * self.batch_size + self.shard_offset
            yield permutation[offset : offset + self.shard_size].tolist()


@dataclass
class TrainResult:
    steps: int
    final_loss: float
    model_dir: Path
    # The last validation loss (nan without validation_episodes).
    validation_loss: float = math.nan

    def losses(self) -> str:
        """The final training loss, and the validation loss where there is one, as a phrase."""
        validation = "" if math.isnan(self.validation_loss) else f", validation loss {self.validation_loss:.4f}"
        return f"final loss {self.final_loss:.4f}{validation}"


def _hold_in_memory(dataset: Dataset, setting: bool | None, world: World) -> None:
    """``keep_data_in_memory`` as ``--train.data_in_memory`` says (null: where it fits); each process of a
    launch holds its own copy, so each may take its share of the memory."""
    if setting is False:
        return
    try:
        held = keep_data_in_memory(dataset, max_share_of_memory=0.8 / world.size)
    except ValueError as error:
        if setting:
            raise ValueError(f"--train.data_in_memory true: {error} (null reads the videos where it does not fit)") from error
        if world.is_main:
            print(f"reading the training data from its videos: {error}")
        return
    if world.is_main and held:
        print(f"training data held in memory: {held / 2**30:.2f} GiB")


def train(
    policy: HealthConditionedVLA,
    dataset,
    config: TrainConfig,
    output_dir: str | os.PathLike,
    trainable: Sequence[str] | None = None,
    logger_type: str = "csv",
) -> TrainResult:
    """Train ``policy`` on ``dataset`` (from ``hvla.data.open_training_dataset``) with chunk L1 BC.

    ``trainable`` names parameter groups to train (``policy.parameter_groups()``); None trains
    everything. With ``config.validation_episodes`` whole episodes are held out (:func:`hold_out_episodes`)
    and the eval-mode loss on a fixed draw of their frames is logged as ``loss_bc_validation``
    before training and every ``validate_every`` steps (rank 0 alone; training's RNG is left as it
    was, so resuming stays exact). Resumes from ``output_dir/latest`` when it exists (on any device). Refuses a dataset
    of other image or state sizes than the model's (:func:`check_dataset_fits`); warns when a
    dataset holds no successful episode (see :func:`warn_without_successes`). ``policy`` is moved to
    ``config.device`` and stays there; each batch crosses to it once. Inside
    ``hvla.distributed.process_group`` every process calls it alike and trains its shard of each batch.
    """
    output_dir = Path(output_dir)
    world = current_world()
    device = resolve_device(config.device, "--train.device")
    check_dataset_fits(policy, dataset)
    if world.is_main:
        warn_without_successes(dataset)
    output_dir.mkdir(parents=True, exist_ok=True)
    _hold_in_memory(dataset, config.data_in_memory, world)
    dataset, validation = hold_out_episodes(dataset, config.validation_episodes, config.seed)
    torch.manual_seed(config.seed + world.rank)
    policy.to(device)
    if trainable is None:
        policy.requires_grad_(True)
    else:
        policy.set_trainable(trainable)
    trained = [(name, p) for name, p in policy.named_parameters() if p.requires_grad]
    parameters = [p for _, p in trained]
    loss_module = chunk_bc_loss(policy)
    optimizer = torch.optim.AdamW(parameters, lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, config.learning_rate_factor)
    ema = ParameterEMA(trained, config.ema_decay) if config.ema_decay is not None else None
    history: list[tuple[int, float]] = []
    validation_history: list[tuple[int, float]] = []
    step, rng_state = _resume(output_dir, policy, optimizer, scheduler, ema, config, history, validation_history)
    validate = (
        _validation_loss_fn(policy, loss_module, validation, config, device, ema) if validation is not None and world.is_main else None
    )
    model = data_parallel(loss_module)  # after the resume, which loads weights in place

    logger = get_logger(logger_type, logger_name=str(output_dir / "logs"), experiment_name="train") if world.is_main else None
    micro = config.grad_accumulation
    sampler = StepBatchSampler(
        len(dataset), config.batch_size, config.seed, step * micro, config.steps * micro, world.rank, world.size
    )
    # batch_size=1 and shuffle=False are what DataLoader demands alongside a batch_sampler.
    loader = make_dataloader(
        dataset,
        batch_size=1,
        shuffle=False,
        batch_sampler=sampler,
        num_workers=config.num_workers,
        pin_memory=device.type == "cuda",
    )
    batches = iter(loader)  # draws the loader's base seed from torch's RNG: restore it afterwards
    if rng_state is not None:
        torch.set_rng_state(rng_state)
    if validate is not None and step == 0:
        validation_history.append((0, validate()))
        logger.log_scalar("loss_bc_validation", validation_history[-1][1], step=0)
    policy.train()
    progress = tqdm(total=config.steps, initial=step, desc="training", unit="step", disable=not world.is_main)
    running, micro_done = 0.0, 0
    for batch in batches:
        batch = add_bc_targets(batch_to_tensordict(batch).to(device, non_blocking=True), policy, config.clip_action_targets)
        with gradient_sync(model, sync=micro_done + 1 == micro):
            with autocast(device, config.precision):
                loss = model(batch)["loss_bc"]
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite loss {loss.item()} at step {step}")
            loss = global_batch_loss(loss, (~batch[ACTION_IS_PAD_KEY]).sum())
            (loss / micro).backward()
        running += loss.item() / micro
        micro_done += 1
        if micro_done < micro:
            continue
        running = mean_over_ranks(running, device)
        if config.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(parameters, config.grad_clip)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        if ema is not None:
            ema.update()
        step += 1
        history.append((step, running))
        if logger is not None and (step % config.log_every == 0 or step == config.steps):
            logger.log_scalar("loss_bc", running, step=step)
            logger.log_scalar("lr", scheduler.get_last_lr()[0], step=step)
        progress.update()
        progress.set_postfix(loss=f"{running:.4f}")
        running, micro_done = 0.0, 0
        if validate is not None and (step % config.validate_every == 0 or step == config.steps):
            validation_history.append((step, validate()))
            logger.log_scalar("loss_bc_validation", validation_history[-1][1], step=step)
            progress.set_postfix(loss=f"{history[-1][1]:.4f}", validation=f"{validation_history[-1][1]:.4f}")
        if step % config.checkpoint_every == 0 or step == config.steps:
            rng_by_rank = gather_objects(torch.get_rng_state())
            if world.is_main:
                state = {
                    "step": step,
                    "config": dataclasses.asdict(config),
                    "optimizer": cpu_copy(optimizer.state_dict()),
                    "scheduler": scheduler.state_dict(),
                    "rng": rng_by_rank[0],
                    "history": history,
                    "validation_history": validation_history,
                }
                if ema is not None:
                    state["ema"] = ema.state_dict()
                if world.size > 1:
                    state["rng_by_rank"] = rng_by_rank
                save_checkpoint(output_dir, f"step-{step:07d}", policy, state)
    progress.close()
    policy.eval()
    if ema is not None:
        ema.copy_to_parameters()
    model_dir = output_dir / "model"
    if world.is_main:
        policy.save_pretrained(model_dir)
        plot_loss_curve(history, output_dir / "loss_curve.png", validation_history)
    barrier()  # the model is written before any process goes on to read it
    last_validation = validation_history[-1][1] if validation_history else math.nan
    return TrainResult(step, history[-1][1] if history else math.nan, model_dir, last_validation)


def _validation_loss_fn(
    policy: HealthConditionedVLA,
    loss_module,
    validation: Subset,
    config: TrainConfig,
    device: torch.device,
    ema: ParameterEMA | None = None,
) -> Callable[[], float]:
    """A function returning the eval-mode BC loss over a fixed draw of ``validation``'s frames,
    weighted by each batch's unpadded chunk steps, leaving the policy's mode and torch's RNG as they were;
    with ``ema``, the loss of the averaged weights (the ones the run saves)."""
    draw = torch.randperm(len(validation), generator=torch.Generator().manual_seed(config.seed))[: config.validation_frames]
    frames = Subset(validation, sorted(draw.tolist()))

    def validation_loss() -> float:
        was_training = policy.training
        policy.eval()
        total, weight = 0.0, 0
        averaged = ema.swapped_in() if ema is not None else contextlib.nullcontext()
        with torch.random.fork_rng(devices=[]), torch.no_grad(), averaged:
            for batch in make_dataloader(frames, batch_size=config.batch_size, shuffle=False, num_workers=config.num_workers):
                batch = add_bc_targets(batch_to_tensordict(batch).to(device), policy, config.clip_action_targets)
                with autocast(device, config.precision):
                    loss = loss_module(batch)["loss_bc"]
                count = int((~batch[ACTION_IS_PAD_KEY]).sum())
                total, weight = total + loss.item() * count, weight + count
        policy.train(was_training)
        return total / weight

    return validation_loss


def check_dataset_fits(policy: HealthConditionedVLA, dataset: Dataset) -> None:
    """Raise ValueError unless each dataset (of a ``ConcatDataset`` too, from ``open_training_dataset``)
    holds what ``policy`` reads: both cameras at its image size, its state and action sizes."""
    config = policy.config
    size = config.backbone.image_size
    cameras = set(CAMERA_FEATURES.values())
    reads = {
        **dict.fromkeys(CAMERA_FEATURES.values(), (3, size, size)),
        OBS_STATE: (config.state_dim,),
        ACTION: (config.head.action_dim,),
    }
    for part in dataset_parts(dataset):
        shapes = part.policy_shapes
        wrong = {name: shape for name, shape in reads.items() if shapes[name] != shape}
        if wrong:
            details = "; ".join(
                f"{part.feature_map.source(name)} is {shapes[name]}, the model reads {shape}" for name, shape in wrong.items()
            )
            hint = f" (resize the cameras with --data.features.image_size {size})" if cameras & set(wrong) else ""
            raise ValueError(f"dataset at {part.root} does not fit the model: {details}{hint}")


def warn_without_successes(dataset: Dataset) -> None:
    """Warn for each dataset (of a ``ConcatDataset`` too) whose recorded episodes all failed.

    Cloning only failures teaches failing; a DAgger round's labelled rollouts may legitimately
    fail, so this warns rather than refuses. Datasets without ``meta.success`` are not checked.
    """
    for part in dataset_parts(dataset):
        if META_SUCCESS in part.meta.features and not read_episode_metadata(part.root)["success"].any():
            warnings.warn(
                f"{part.root} holds no successful episode ({part.meta.total_episodes} episodes, all failed): "
                "behaviour cloning on it imitates failures",
                stacklevel=3,
            )


def _resume(
    output_dir, policy, optimizer, scheduler, ema: ParameterEMA | None, config: TrainConfig, history, validation_history
) -> tuple[int, torch.Tensor | None]:
    """Load the latest checkpoint into the given objects; returns its step and this process's RNG state.

    Resumed by another number of processes, rank 0 takes the saved rank 0's state and the others
    keep their fresh ``seed + rank`` streams.
    """

    def check(state: dict) -> None:
        free = ["steps", "num_workers", "data_in_memory", "device", "precision", "validate_every", "validation_frames"]
        saved_config = TrainConfig(**state["config"])
        if all(saved_config.learning_rate_factor(s) == config.learning_rate_factor(s) for s in range(state["step"])):
            # The schedule only differs after the checkpoint, e.g. a decay added to extend a run.
            free += ["warmup_steps", "decay_step", "decay_factor"]
        saved = dataclasses.asdict(saved_config)  # settings added since the checkpoint take their defaults
        check_same_settings(output_dir, saved, dataclasses.asdict(config), free=free)

    state = load_checkpoint(output_dir, policy, check=check)
    if state is None:
        return 0, None
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    if ema is not None:
        ema.load_state_dict(state["ema"])
    for group, base_lr in zip(optimizer.param_groups, scheduler.base_lrs, strict=True):
        group["lr"] = base_lr * config.learning_rate_factor(scheduler.last_epoch)  # the next step's, under this schedule
    history.extend(state["history"])
    validation_history.extend(state.get("validation_history", []))
    world = current_world()
    rng_by_rank = state.get("rng_by_rank", [state["rng"]])
    if world.is_main:
        print(f"resuming {output_dir} from step {state['step']}")
    if len(rng_by_rank) == world.size:
        return int(state["step"]), rng_by_rank[world.rank]
    return int(state["step"]), state["rng"] if world.is_main else None
