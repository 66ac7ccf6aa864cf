"""Throughput of hvla.data: episodes/s and frames/s written, frames/s read with 8-step action chunks.

Synthetic two-camera episodes (smoothly moving images, random state and action) are recorded in
video mode and in PNG image mode; writing time covers opening, every ``add_episode`` and closing
(finalize and exact quantiles). Reading iterates one shuffled epoch through ``make_dataloader``
(batch 8), worker start-up included. On a busy 2-core machine torch's two default intra-op
threads can make in-process PNG decoding 30x slower, intermittently; ``--torch-threads 1`` shows
the unaffected rate (DataLoader workers always use one thread).

    .venv/bin/python benchmarks/dataset_write.py [--episodes 10 --length 60 --size 128 --torch-threads 1]
"""

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import datasets
import torch
from tensordict import TensorDict

from hvla.data import (
    EpisodeMetadata,
    EpisodeWriter,
    RecordingConfig,
    Source,
    make_dataloader,
    open_training_dataset,
)
from hvla.data.synthetic import synthetic_rollout


def time_writing(root: Path, rollouts: list[TensorDict], size: int, use_videos: bool) -> float:
    metadata = EpisodeMetadata(task_id=0, init_state_id=0, source=Source.SCRIPTED)
    start = time.perf_counter()
    with EpisodeWriter(RecordingConfig(root, image_size=(size, size), use_videos=use_videos)) as writer:
        for rollout in rollouts:
            writer.add_episode(rollout, metadata)
    return time.perf_counter() - start


def time_reading(root: Path, num_workers: int) -> tuple[int, float]:
    loader = make_dataloader(open_training_dataset(root), batch_size=8, num_workers=num_workers)
    start = time.perf_counter()
    frames = sum(batch["action"].shape[0] for batch in loader)
    return frames, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--length", type=int, default=60)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--torch-threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.torch_threads)
    datasets.disable_progress_bars()
    rollouts = [synthetic_rollout(args.length, args.size, seed) for seed in range(args.episodes)]
    frames = args.episodes * args.length
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for mode, use_videos in (("video", True), ("image", False)):
            root = Path(tmp) / mode
            seconds = time_writing(root, rollouts, args.size, use_videos)
            rows.append((mode, "write", f"{args.episodes / seconds:.2f}", f"{frames / seconds:.0f}"))
            for num_workers in (0, 2):
                read, seconds = time_reading(root, num_workers)
                rows.append((mode, f"read, {num_workers} workers", "", f"{read / seconds:.0f}"))
    print(
        f"{args.episodes} episodes x {args.length} frames, 2 cameras {args.size}x{args.size}, "
        f"{os.cpu_count()} CPU cores, {args.torch_threads} torch threads"
    )
    print(f"{'storage':<8} {'operation':<18} {'episodes/s':>10} {'frames/s':>9}")
    for row in rows:
        print(f"{row[0]:<8} {row[1]:<18} {row[2]:>10} {row[3]:>9}")


if __name__ == "__main__":
    main()
