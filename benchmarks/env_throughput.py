"""Env steps/s of the degraded arm on this machine, side by side.

Rows: raw ``mj_step`` of the same scene (the physics bound: 25 MuJoCo steps per 20 Hz env step),
the simulation core (physics + operational-space control + observation), and the TorchRL env
driven by ``env.rollout`` with random actions: state only, two 128x128 cameras, two 256x256
cameras, one env and ``ParallelEnv`` workers. Single-env rows use one thread (one core).

    python benchmarks/env_throughput.py [--steps 400] [--workers 2]
"""

import argparse
import time
from functools import partial

import hvla  # noqa: F401  (sets MUJOCO_GL before MuJoCo is imported)
import mujoco
import numpy as np
import torch
from torchrl.envs import ParallelEnv

from hvla.envs import DegradedArmEnv
from hvla.envs.sim import ArmSim, SimConfig


def physics_bound(steps: int) -> float:
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(0, 0, np.ones(7))
    substeps = sim.config.physics_steps_per_action
    start = time.perf_counter()
    mujoco.mj_step(sim.model, sim.data, nstep=steps * substeps)
    return steps / (time.perf_counter() - start)


def sim_core(steps: int, cameras: tuple[str, ...], size: int, physics_steps_per_control: int = 5) -> float:
    sim = ArmSim(SimConfig(image_size=size, cameras=cameras, physics_steps_per_control=physics_steps_per_control))
    sim.reset(0, 0, np.ones(7))
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(steps):
        sim.step(rng.uniform(-1, 1, 7))
        sim.state()
        sim.images()
    rate = steps / (time.perf_counter() - start)
    sim.close()
    return rate


def tracking(physics_steps_per_control: int) -> np.ndarray:
    """End-effector displacement (m) after a fixed sequence of saturated commands."""
    sim = ArmSim(SimConfig(cameras=(), physics_steps_per_control=physics_steps_per_control))
    sim.reset(2, 0, np.ones(7))
    start = sim.state()[:3].copy()
    for action in ([0, 1, 0], [1, 0, 0], [0, 0, -1], [0, -1, 1]):
        for _ in range(8):
            sim.step(np.r_[action, 0, 0, 0, -1.0])
    return sim.state()[:3] - start


def make_env(cameras: tuple[str, ...], size: int, seed: int = 0) -> DegradedArmEnv:
    return DegradedArmEnv(task_id=0, cameras=cameras, image_size=size, seed=seed)


def torchrl_rollout(steps: int, cameras: tuple[str, ...], size: int, workers: int = 1) -> float:
    if workers == 1:
        env = make_env(cameras, size)
    else:
        env = ParallelEnv(workers, [partial(make_env, cameras, size, seed) for seed in range(workers)])
    env.rollout(5, break_when_any_done=False)  # warm up (workers start, renderer contexts)
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    rate = steps * workers / (time.perf_counter() - start)
    env.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    two = ("agentview", "wrist")
    rows = [
        ("raw mj_step x25 (physics bound)", "-", 1, physics_bound(args.steps * 4)),
        ("sim core, OSC every physics step", "state only", 1, sim_core(args.steps, (), 128, 1)),
        ("sim core, OSC every 5 steps (default)", "state only", 1, sim_core(args.steps, (), 128)),
        ("sim core", "2 x 128x128", 1, sim_core(args.steps, two, 128)),
        ("TorchRL env.rollout", "state only", 1, torchrl_rollout(args.steps, (), 128)),
        ("TorchRL env.rollout", "2 x 128x128", 1, torchrl_rollout(args.steps, two, 128)),
        ("TorchRL env.rollout", "2 x 256x256", 1, torchrl_rollout(args.steps // 2, two, 256)),
        ("TorchRL ParallelEnv", "state only", args.workers, torchrl_rollout(args.steps, (), 128, args.workers)),
        ("TorchRL ParallelEnv", "2 x 128x128", args.workers, torchrl_rollout(args.steps, two, 128, args.workers)),
    ]
    print(f"| {'what':40s} | {'cameras':12s} | envs | env steps/s |")
    print(f"|{'-' * 42}|{'-' * 14}|------|-------------|")
    for what, cameras, envs, rate in rows:
        print(f"| {what:40s} | {cameras:12s} | {envs:4d} | {rate:11.0f} |")
    every, held = tracking(1), tracking(5)
    print(
        f"\neef displacement over 32 saturated steps: OSC every physics step {np.round(every, 4)} m, "
        f"every 5 steps {np.round(held, 4)} m (largest difference {np.abs(every - held).max() * 1000:.1f} mm)"
    )


if __name__ == "__main__":
    main()
