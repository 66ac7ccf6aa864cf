"""Training across processes: two CPU processes (gloo) end with the weights one process trains on the same global batches.

The two processes are forked from the test with the environment ``torchrun`` gives its workers,
so they start in well under a second instead of importing everything anew.
"""

import dataclasses
import os
import socket
from pathlib import Path

import pytest
import test_training
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from safetensors.torch import load_file
from test_rl import TINY
from torch import nn

from hvla.configs import parse_config
from hvla.configs.pretrain import PretrainConfig
from hvla.data import load_quantile_stats, open_training_dataset
from hvla.distributed import World, current_world, data_parallel, main_process_first, process_group
from hvla.modules import HealthConditionedVLA
from hvla.trainers import TRAINER_STATE, StepBatchSampler, TrainConfig, latest_checkpoint, train

#: Without the head's training noise: each process draws its own (as augmentations), so with it two
#: processes train like one in distribution but not to float tolerance.
BASE = dataclasses.replace(TINY, use_health=False, head=dataclasses.replace(TINY.head, stem_noise_std=0.0))
#: Two micro-batches per step, so DDP's no_sync accumulation is exercised; a checkpoint every 2 steps.
CONFIG = dict(batch_size=8, grad_accumulation=2, lr=3e-3, warmup_steps=2, num_workers=0, log_every=1, checkpoint_every=2)
RUNS = ("pretrain", "finetune")
dataset_root = test_training.dataset_root  # the fixture: two healthy expert episodes


def train_both(dataset_root: Path, output: Path) -> None:
    """What one process and each of the two run alike: pretraining every parameter of a base (stopped
    after 2 steps and resumed to 4), then fine-tuning that base's health projector and residual."""
    dataset = open_training_dataset(dataset_root)
    for steps in (2, 4):
        torch.manual_seed(0)
        base = HealthConditionedVLA(BASE)
        base.set_normalization_stats(load_quantile_stats(dataset_root))
        pretrained = train(base, dataset, TrainConfig(steps=steps, **CONFIG), output / "pretrain")
    policy = HealthConditionedVLA.from_base(pretrained.model_dir, health_residual=True)
    train(policy, dataset, TrainConfig(steps=3, **CONFIG), output / "finetune", trainable=["health_projector", "health_residual"])


def _worker(rank: int, world_size: int, port: int, dataset_root: Path, output: Path) -> None:
    """One of the processes, with the environment torchrun sets."""
    os.environ.update(
        RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world_size), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    torch.set_num_threads(1)
    with process_group("cpu") as world:
        assert world == World(rank, world_size, rank)
        shared = output / "written_by_rank_0_first"
        with main_process_first():  # as the recipes record their data
            if world.is_main:
                output.mkdir(parents=True)
                shared.touch()
            assert shared.is_file()
        train_both(dataset_root, output)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _final(run: Path) -> tuple[dict[str, torch.Tensor], dict]:
    """The final model's weights, less the attention's key bias, and the last checkpoint's trainer state.

    The key bias gets no gradient (softmax ignores a shift shared by every key): Adam turns its
    rounding-level gradients into full-size steps, so it follows the rounding, not the batch.
    """
    weights = load_file(next((run / "model").glob("model-*.safetensors")))
    width = BASE.backbone.width
    for name in [n for n in weights if n.endswith("self_attn.in_proj_bias")]:
        bias = weights.pop(name)
        weights[name] = torch.cat([bias[:width], bias[2 * width :]])
    return weights, torch.load(latest_checkpoint(run) / TRAINER_STATE, weights_only=False)


def test_two_processes_train_the_weights_one_process_trains(dataset_root, tmp_path):
    # The processes fork before this one trains (forked processes inherit no video decoder then).
    mp.start_processes(_worker, args=(2, _free_port(), dataset_root, tmp_path / "two"), nprocs=2, start_method="fork")
    train_both(dataset_root, tmp_path / "one")
    for run in RUNS:
        (one, one_state), (two, two_state) = _final(tmp_path / "one" / run), _final(tmp_path / "two" / run)
        assert one.keys() == two.keys()
        for name, value in one.items():
            torch.testing.assert_close(two[name], value, rtol=1e-5, atol=1e-6, msg=f"{run}: {name}")
        # The logged loss is the global batch's, and each process resumes its own RNG stream.
        torch.testing.assert_close(torch.tensor(two_state["history"]), torch.tensor(one_state["history"]), rtol=1e-5, atol=1e-6)
        rank_streams = two_state["rng_by_rank"]
        assert len(rank_streams) == 2 and not torch.equal(*rank_streams) and "rng_by_rank" not in one_state


def test_shards_of_a_batch_are_disjoint_and_together_the_batch():
    whole = list(StepBatchSampler(50, 8, seed=3, start=5, stop=12))
    shards = [list(StepBatchSampler(50, 8, seed=3, start=5, stop=12, shard=r, num_shards=4)) for r in range(4)]
    assert [sum((s[k] for s in shards), []) for k in range(len(whole))] == whole
    with pytest.raises(ValueError, match="does not split"):
        StepBatchSampler(50, 8, seed=3, start=0, stop=1, shard=0, num_shards=3)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--train.batch_size", "10"], "--train.batch_size 10 must be a multiple of the 4 processes torchrun launched"),
        (["--train.device", "cuda:1"], "--train.device cuda:1 names one GPU but torchrun launched 4 processes"),
        (["--train.device", "mps"], "--train.device mps: training across processes runs on cuda"),
    ],
)
def test_a_launch_the_batch_or_device_cannot_split_over_stops_at_parse_time(monkeypatch, flags, message):
    monkeypatch.setenv("WORLD_SIZE", "4")
    with pytest.raises(SystemExit, match=message):
        parse_config(PretrainConfig, flags)


def test_outside_torchrun_the_world_is_one_process_and_nothing_is_wrapped():
    module = nn.Linear(2, 2)
    with process_group("cpu") as world:
        assert world == current_world() == World() and world.is_main
        assert not dist.is_initialized()
        assert data_parallel(module) is module
