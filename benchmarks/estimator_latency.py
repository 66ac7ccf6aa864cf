"""Per-step CPU cost of health estimation: the HealthEstimator call and the env transforms that keep its window.

Run: ``python benchmarks/estimator_latency.py [--threads 1] [--checkpoint outputs/estimator/model]``.
Prints the median ms per call of the estimator on one window (as in an episode: once per env
step) and on a batch of 32, and the extra ms per env step that the window transforms add to a
state-only env (``proprio_window`` vs none, through TorchRL). The default estimator is a fresh
one of the default config: the cost depends on the shape, not on the weights.
"""

import argparse
import statistics
from pathlib import Path

import torch
from policy_latency import median_ms  # this folder is on sys.path when the script runs
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, TransformedEnv

from hvla.envs import DegradedArmEnv
from hvla.keys import PROPRIO_FRAME_DIM, PROPRIO_WINDOW_KEY
from hvla.modules import HealthEstimator


def env_step_ms(transforms: list, steps: int) -> float:
    """Median ms per step of a state-only env rollout with ``transforms`` (and InitTracker)."""
    env = TransformedEnv(DegradedArmEnv(task_id=0, cameras=(), max_episode_steps=steps), Compose(*transforms, InitTracker()))
    env.set_seed(0)
    per_step = [median_ms(lambda: env.rollout(steps, break_when_any_done=False), 1, 1) / steps for _ in range(3)]
    env.close()
    return statistics.median(per_step)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--checkpoint", type=Path, default=None, help="a HealthEstimator.save_pretrained directory")
    parser.add_argument("--repeats", type=int, default=300, help="timed estimator calls")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    estimator = (HealthEstimator() if args.checkpoint is None else HealthEstimator.from_pretrained(args.checkpoint)).eval()
    window = estimator.config.window
    print(f"HealthEstimator (window {window}, hidden {list(estimator.config.hidden_dims)}), {args.threads} thread(s):")
    for batch in (1, 32):
        shape = (batch, window, PROPRIO_FRAME_DIM) if batch > 1 else (window, PROPRIO_FRAME_DIM)
        inputs = TensorDict({PROPRIO_WINDOW_KEY: torch.randn(shape)}, batch_size=shape[:-2])
        with torch.no_grad():
            ms = median_ms(lambda inputs=inputs: estimator(inputs), 20, args.repeats)
        print(f"  estimator call, batch {batch:>2}: {ms:.3f} ms")
    plain, windowed = env_step_ms([], 200), env_step_ms([estimator.env_transforms()], 200)
    print(f"  env step, state only: {plain:.3f} ms without the window, {windowed:.3f} ms with it (+{windowed - plain:.3f} ms)")


if __name__ == "__main__":
    main()
