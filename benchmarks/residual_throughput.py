"""Env steps/s of residual-PPO collection: the residual alone between chunk starts, and the whole pipeline.

    python benchmarks/residual_throughput.py --num_envs "16,64" --collector_workers "1,2" --steps 256

Numbers through TorchRL's collectors, for each ``--num_envs`` (arms per batched env) and
``--collector_workers`` (processes, one batched env each, as ``--residual.collector_workers``):

- *residual alone*: the residual's MLP acting on the batched arms with no camera (what runs
  between chunk starts: the chunk policy's plan is fixed, nothing renders), once with the env's
  language instruction carried through every step (a plain ``DegradedArmEnv``) and once without
  it, as ``hvla.envs.refine.make_residual_env`` steps;
- *with the chunk policy*: the shipped checkpoint plans from two rendered cameras at each row's
  chunk starts, the residual acts at every step (what training collects, ``make_residual_env``).

One worker collects in this process on one thread; more workers run torchrl's multi-process
collector, one thread each.
"""

import argparse
import functools
import time

import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import Compose, ExcludeTransform, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType

import hvla  # noqa: F401  (headless rendering)
from hvla.configs.rl_refine import BC_CHECKPOINT
from hvla.envs import DegradedArmEnv
from hvla.envs.health_transforms import HealthDistribution
from hvla.envs.refine import make_residual_env
from hvla.keys import ACTION_DIM, INSTRUCTION_KEY
from hvla.modules import HealthConditionedVLA
from hvla.modules.residual import (
    BASE_ACTION_KEY,
    CHUNK_STEP_KEY,
    ResidualActor,
    make_residual_policy,
    residual_chunk_policy,
)


class FixedPlan(torch.nn.Module):
    """A constant base action and step index: the chunk's plan, already made."""

    def forward(self, health: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.zeros(*health.shape[:-1], ACTION_DIM), torch.zeros(health.shape[:-1], dtype=torch.long)


def camera_free_env(num_envs: int, carry_instruction: bool) -> TransformedEnv:
    """Batched arms without cameras, the instruction carried through every step or left out."""
    transforms = InitTracker() if carry_instruction else Compose(ExcludeTransform(INSTRUCTION_KEY), InitTracker())
    return TransformedEnv(DegradedArmEnv(num_envs=num_envs, cameras=()), transforms)


def steps_per_second(make_env, policy, num_envs: int, workers: int, steps: int) -> float:
    """Env steps/s over ``steps`` steps per arm and worker, after one warm-up batch."""
    frames = num_envs * 16 * workers
    if workers == 1:
        collector = Collector(make_env(), policy, frames_per_batch=frames, total_frames=-1, exploration_type=ExplorationType.RANDOM)
    else:
        collector = Collector(
            [make_env] * workers,
            policy,
            num_collectors=workers,
            sync=True,
            frames_per_batch=frames,
            total_frames=-1,
            exploration_type=ExplorationType.RANDOM,
        )
    batches = iter(collector)
    next(batches)
    started, collected = time.perf_counter(), 0
    while collected < num_envs * steps * workers:
        collected += next(batches).numel()
    rate = collected / (time.perf_counter() - started)
    collector.shutdown()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num_envs", default="16", help="comma-separated arm counts, e.g. 16,64")
    parser.add_argument("--collector_workers", default="1", help="comma-separated collector process counts, e.g. 1,2")
    parser.add_argument("--steps", type=int, default=256, help="steps per arm measured")
    args = parser.parse_args()
    torch.set_num_threads(1)
    actor = ResidualActor()
    plan = TensorDictModule(FixedPlan(), in_keys=[("observation", "health")], out_keys=[BASE_ACTION_KEY, CHUNK_STEP_KEY])
    fixed_plan = make_residual_policy(plan, actor, explore=True)
    policy = HealthConditionedVLA.from_pretrained(BC_CHECKPOINT).eval()
    chunk_planning = make_residual_policy(residual_chunk_policy(policy), actor, explore=True)
    health = HealthDistribution(num_degraded=(1, 2), weakness=(0.2, 0.95), continuous=True)
    for workers in (int(count) for count in args.collector_workers.split(",")):
        for num_envs in (int(count) for count in args.num_envs.split(",")):
            where = f"{num_envs} arms x {workers} worker{'s' if workers > 1 else ''}"
            for carried, carry in (("carried", True), ("left out", False)):
                rate = steps_per_second(functools.partial(camera_free_env, num_envs, carry), fixed_plan, num_envs, workers, args.steps)
                print(f"residual alone (no rendering), instruction {carried}, {where}: {rate:.0f} env steps/s")
            make_env = functools.partial(make_residual_env, num_envs, health, policy.config.backbone.image_size, (0,))
            rate = steps_per_second(make_env, chunk_planning, num_envs, workers, args.steps)
            print(f"with the chunk policy (2 cameras rendered at chunk starts), {where}: {rate:.0f} env steps/s")


if __name__ == "__main__":
    main()
