"""Env steps/s of the degraded arm on this machine, side by side.

Rows: raw ``mj_step`` of the same scene (the physics bound: 25 MuJoCo steps per 20 Hz env step),
the simulation core (physics + operational-space control + observation), and the TorchRL env
driven by ``env.rollout`` with random actions: state only, two 128x128 cameras, two 256x256
cameras, one env, ``ParallelEnv`` workers, and the in-process batched env (``num_envs=N``: N
simulations stepped in one call on one core). Single-process rows use one thread (one core).
With the ``libero`` extra installed, the same TorchRL rollouts run on the LIBERO backend
(same cameras and resolution, LIBERO's default and ``fast_render`` visuals) and the ratio
ours / LIBERO is printed, with a LIBERO reset's cost with the model rebuilt and kept
(``--no-libero`` skips them). Each of our rows is the median of
``--repeats`` runs with its range (this machine's speed drifts by +-25% within minutes).
Also printed: the two-camera frame with MuJoCo's default box tessellation vs ours, and the
simulation core with llvmpipe's default worker threads vs none (``LP_NUM_THREADS=0``, what
``import hvla`` sets), the latter in a child process since the driver reads it at start-up.

    python benchmarks/env_throughput.py [--steps 400] [--repeats 3] [--workers 2] [--libero-steps 40]
"""

import argparse
import hashlib
import importlib.util
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from functools import partial

import mujoco
import numpy as np
import torch
from torchrl.envs import ParallelEnv

import hvla  # noqa: F401  (sets MUJOCO_GL before MuJoCo is imported)
from hvla.envs import DegradedArmEnv, EnvBackend
from hvla.envs.sim import ArmSim, MultiCameraRenderer, SimConfig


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


def repeated(measure: Callable[[], float], repeats: int) -> tuple[float, float, float]:
    """(median, min, max) of ``repeats`` calls of ``measure``."""
    rates = [measure() for _ in range(repeats)]
    return statistics.median(rates), min(rates), max(rates)


def task_start_frames(sim: ArmSim, renderer: MultiCameraRenderer) -> np.ndarray:
    """Every camera's frame at the first init state of every task, stacked [N, 3, H, W]."""
    frames = []
    for task in range(sim.num_tasks):
        sim.reset(task, 0, np.ones(7))
        frames += renderer.render(sim.model, sim.data)
    return np.stack(frames)


def frame_digest(size: int = 128) -> str:
    """SHA-1 of :func:`task_start_frames` with both cameras (to compare GL settings)."""
    sim = ArmSim(SimConfig(cameras=()))
    renderer = MultiCameraRenderer(sim.model, size, ("agentview", "wrist"))
    digest = hashlib.sha1(task_start_frames(sim, renderer).tobytes()).hexdigest()
    renderer.close()
    sim.close()
    return digest


def sim_core_with_render_threads(threads: int, steps: int, repeats: int) -> tuple[float, float, float, str]:
    """The two-camera simulation core in a child process whose llvmpipe uses ``threads`` worker
    threads: (median, min, max) steps/s and the child's :func:`frame_digest`."""
    code = (
        "import sys; sys.path.insert(0, 'benchmarks'); import env_throughput as e; "
        f"print(*e.repeated(lambda: e.sim_core({steps}, ('agentview', 'wrist'), 128), {repeats}), e.frame_digest())"
    )
    env = {**os.environ, "LP_NUM_THREADS": str(threads)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    *rates, digest = out.stdout.split()[-4:]
    median, low, high = map(float, rates)
    return median, low, high, digest


def box_tessellation(frames: int, size: int = 128) -> tuple[float, float, float, str]:
    """Two-camera frame time (ms) with MuJoCo's default box tessellation (4x4 quads per face) and
    ours (1), the share of pixels of :func:`task_start_frames` that differ, and the visible geoms."""
    two = ("agentview", "wrist")
    timings, images = [], []
    for numquads in (4, 1):
        sim = ArmSim(SimConfig(cameras=()))
        sim.model.vis.quality.numquads = numquads  # read when the renderer builds its display lists
        renderer = MultiCameraRenderer(sim.model, size, two)
        images.append(task_start_frames(sim, renderer))
        start = time.perf_counter()
        for _ in range(frames):
            renderer.render(sim.model, sim.data)
        timings.append((time.perf_counter() - start) / frames * 1e3)
        renderer.close()
        visible = sim.model.geom_group < 3
        boxes = int((sim.model.geom_type[visible] == mujoco.mjtGeom.mjGEOM_BOX).sum())
        geoms = f"{boxes} of {int(visible.sum())} visible geoms are boxes"
        sim.close()
    differing = float(np.any(images[0] != images[1], axis=1).mean())
    return timings[0], timings[1], differing, geoms


def tracking(physics_steps_per_control: int) -> np.ndarray:
    """End-effector displacement (m) after a fixed sequence of saturated commands."""
    sim = ArmSim(SimConfig(cameras=(), physics_steps_per_control=physics_steps_per_control))
    sim.reset(2, 0, np.ones(7))
    start = sim.state()[:3].copy()
    for action in ([0, 1, 0], [1, 0, 0], [0, 0, -1], [0, -1, 1]):
        for _ in range(8):
            sim.step(np.r_[action, 0, 0, 0, -1.0])
    return sim.state()[:3] - start


def make_env(
    cameras: tuple[str, ...], size: int, seed: int = 0, backend: EnvBackend = EnvBackend(), num_envs: int | None = None
) -> DegradedArmEnv:
    return backend.make_env(task_id=0, cameras=cameras, image_size=size, seed=seed, num_envs=num_envs)


def torchrl_rollout(
    steps: int,
    cameras: tuple[str, ...],
    size: int,
    workers: int = 1,
    backend: EnvBackend = EnvBackend(),
    num_envs: int | None = None,
) -> float:
    """Env steps/s of ``env.rollout``: ``workers`` > 1 is a ParallelEnv, ``num_envs`` an in-process batched env."""
    if num_envs is not None:
        env, workers = make_env(cameras, size, backend=backend, num_envs=num_envs), num_envs
    elif workers == 1:
        env = make_env(cameras, size, backend=backend)
    else:
        env = ParallelEnv(workers, [partial(make_env, cameras, size, seed) for seed in range(workers)])
    env.rollout(5, break_when_any_done=False)  # warm up (workers start, renderer contexts)
    first = env.reset()  # outside the timing: a LIBERO reset costs more than many steps
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False, tensordict=first, auto_reset=False)
    rate = steps * workers / (time.perf_counter() - start)
    env.close()
    return rate


def libero_reset_ms(hard_reset: bool, resets: int) -> float:
    """Milliseconds per reset of LIBERO task 0 (state only; the settle steps included) after the scene is built."""
    env = DegradedArmEnv(0, backend="libero", cameras=(), hard_reset=hard_reset, seed=0)
    env.reset()
    start = time.perf_counter()
    for _ in range(resets):
        env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return 1000 * elapsed / resets


def compare_with_libero(steps: int) -> None:
    """Both backends through the same TorchRL env.rollout, same cameras and resolution, one core."""
    two = ("agentview", "wrist")
    print(f"\nours vs LIBERO-Spatial task 0, TorchRL env.rollout, one env, {steps} steps per LIBERO row:")
    print(f"| {'cameras':12s} | {'LIBERO visuals':14s} | ours steps/s | LIBERO steps/s | ours / LIBERO |")
    print(f"|{'-' * 14}|{'-' * 16}|--------------|----------------|---------------|")
    for cameras, label in (((), "state only"), (two, "2 x 128x128")):
        ours = torchrl_rollout(max(steps, 200), cameras, 128)
        for fast in ((False, True) if cameras else (False,)):
            libero = torchrl_rollout(steps, cameras, 128, backend=EnvBackend("libero", fast_render=fast))
            visuals = "-" if not cameras else ("fast_render" if fast else "default")
            print(f"| {label:12s} | {visuals:14s} | {ours:12.0f} | {libero:14.1f} | {ours / libero:13.1f} |")
    rebuilt, kept = libero_reset_ms(hard_reset=True, resets=5), libero_reset_ms(hard_reset=False, resets=5)
    print(f"LIBERO reset, task 0, 5 resets each: model rebuilt (LIBERO's default) {rebuilt:.0f} ms, "
          f"kept (ours) {kept:.0f} ms ({rebuilt / kept:.1f}x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--repeats", type=int, default=3, help="runs per row (median and range printed)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--num-envs", type=int, nargs="*", default=[4, 8], help="in-process batched env sizes")
    parser.add_argument("--libero-steps", type=int, default=40, help="steps per LIBERO row (it is slow)")
    parser.add_argument("--no-libero", action="store_true", help="skip the LIBERO comparison")
    args = parser.parse_args()
    torch.set_num_threads(1)
    two, steps = ("agentview", "wrist"), args.steps
    rows: list[tuple[str, str, int, Callable[[], float]]] = [
        ("raw mj_step x25 (physics bound)", "-", 1, partial(physics_bound, steps * 4)),
        ("sim core, OSC every physics step", "state only", 1, partial(sim_core, steps, (), 128, 1)),
        ("sim core, OSC every 5 steps (default)", "state only", 1, partial(sim_core, steps, (), 128)),
        ("sim core", "2 x 128x128", 1, partial(sim_core, steps, two, 128)),
        ("TorchRL env.rollout", "state only", 1, partial(torchrl_rollout, steps, (), 128)),
        ("TorchRL env.rollout", "2 x 128x128", 1, partial(torchrl_rollout, steps, two, 128)),
        ("TorchRL env.rollout", "2 x 256x256", 1, partial(torchrl_rollout, steps // 2, two, 256)),
        ("TorchRL ParallelEnv", "state only", args.workers, partial(torchrl_rollout, steps, (), 128, args.workers)),
        ("TorchRL ParallelEnv", "2 x 128x128", args.workers, partial(torchrl_rollout, steps, two, 128, args.workers)),
    ]
    for n in args.num_envs:
        what = f"TorchRL env.rollout, num_envs={n} (1 core)"
        rows += [
            (what, "state only", n, partial(torchrl_rollout, steps // n, (), 128, num_envs=n)),
            (what, "2 x 128x128", n, partial(torchrl_rollout, steps // n, two, 128, num_envs=n)),
        ]
    print(f"| {'what':40s} | {'cameras':12s} | envs | env steps/s (median) | range |")
    print(f"|{'-' * 42}|{'-' * 14}|------|----------------------|-------|")
    for what, cameras, envs, measure in rows:
        median, low, high = repeated(measure, args.repeats)
        print(f"| {what:40s} | {cameras:12s} | {envs:4d} | {median:20.0f} | {low:.0f}-{high:.0f} |", flush=True)
    if not args.no_libero and importlib.util.find_spec("libero") is not None:
        compare_with_libero(args.libero_steps)
    default_ms, ours_ms, differing, geoms = box_tessellation(steps)
    print(
        f"\ntwo 128x128 cameras, one frame ({geoms}): MuJoCo's default box tessellation {default_ms:.2f} ms, "
        f"ours (numquads=1) {ours_ms:.2f} ms ({default_ms / ours_ms:.2f}x); pixels that differ: {100 * differing:.4f}%"
    )
    cpus = os.cpu_count() or 1
    threaded, inline = (sim_core_with_render_threads(t, steps, args.repeats) for t in (cpus, 0))
    print(
        f"sim core, 2 x 128x128: llvmpipe with {cpus} worker threads (its default) {threaded[0]:.0f} steps/s "
        f"({threaded[1]:.0f}-{threaded[2]:.0f}), without (LP_NUM_THREADS=0, hvla's default) {inline[0]:.0f} "
        f"({inline[1]:.0f}-{inline[2]:.0f}): {inline[0] / threaded[0]:.2f}x; identical frames: {threaded[3] == inline[3]}"
    )
    every, held = tracking(1), tracking(5)
    print(
        f"eef displacement over 32 saturated steps: OSC every physics step {np.round(every, 4)} m, "
        f"every 5 steps {np.round(held, 4)} m (largest difference {np.abs(every - held).max() * 1000:.1f} mm)"
    )


if __name__ == "__main__":
    main()
