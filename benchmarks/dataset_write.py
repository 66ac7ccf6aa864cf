"""Throughput of hvla.data: episodes/s and frames/s written, frames/s read with 8-step action chunks.

Synthetic two-camera episodes (smoothly moving images, random state and action) are recorded in
video mode and in PNG image mode; writing time covers opening, every ``add_episode`` and closing
(finalize and exact quantiles). Reading iterates one shuffled epoch through ``make_dataloader``
(batch 8), worker start-up included, from the stored files and from the data held in memory
(``keep_data_in_memory``: the frames decoded once, whose time is printed beside). On a busy 2-core machine torch's two default intra-op
threads can make in-process PNG decoding 30x slower, intermittently; ``--torch-threads 1`` shows
the unaffected rate (DataLoader workers always use one thread).

    .venv/bin/python benchmarks/dataset_write.py [--episodes 10 --length 60 --size 128 --torch-threads 1]
    .venv/bin/python benchmarks/dataset_write.py --dataset outputs/data/X --dataset-episodes 3   # also ms per item of X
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
    keep_data_in_memory,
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


def time_reading(root: Path, num_workers: int, in_memory: bool) -> tuple[int, float, float]:
    """Frames read in one epoch, its seconds, and the seconds holding the data in memory took first."""
    dataset = open_training_dataset(root)
    start = time.perf_counter()
    if in_memory:
        keep_data_in_memory(dataset)
    holding = time.perf_counter() - start
    loader = make_dataloader(dataset, batch_size=8, num_workers=num_workers)
    start = time.perf_counter()
    frames = sum(batch["action"].shape[0] for batch in loader)
    return frames, time.perf_counter() - start, holding


def time_items(root: Path, episodes: int, items: int = 40) -> tuple[float, float]:
    """Milliseconds per random item of the first ``episodes`` episodes of ``root``, from its files and held in
    memory (the two readers' items compared on the way)."""
    files, held = (open_training_dataset(root, episodes=list(range(episodes))) for _ in range(2))
    keep_data_in_memory(held)
    indices = torch.randperm(len(files), generator=torch.Generator().manual_seed(0))[:items].tolist()
    seconds = []
    for dataset in (files, held):
        start = time.perf_counter()
        for index in indices:
            dataset[index]
        seconds.append(1000 * (time.perf_counter() - start) / len(indices))
    for index in indices:
        a, b = files[index], held[index]
        assert all(not isinstance(v, torch.Tensor) or torch.equal(v, b[k]) for k, v in a.items()), index
    return seconds[0], seconds[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--length", type=int, default=60)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--torch-threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--dataset", type=Path, help="also time single items of this dataset, from files and in memory")
    parser.add_argument("--dataset-episodes", type=int, default=3, help="of its first this many episodes")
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
            for in_memory in (False, True):
                for num_workers in (0, 2):
                    read, seconds, holding = time_reading(root, num_workers, in_memory)
                    where = f"in memory ({holding:.1f} s to hold)" if in_memory else "from files"
                    rows.append((mode, f"read {where}, {num_workers} workers", "", f"{read / seconds:.0f}"))
    print(
        f"{args.episodes} episodes x {args.length} frames, 2 cameras {args.size}x{args.size}, "
        f"{os.cpu_count()} CPU cores, {args.torch_threads} torch threads"
    )
    print(f"{'storage':<8} {'operation':<44} {'episodes/s':>10} {'frames/s':>9}")
    for row in rows:
        print(f"{row[0]:<8} {row[1]:<44} {row[2]:>10} {row[3]:>9}")
    if args.dataset is not None:
        from_files, in_memory = time_items(args.dataset, args.dataset_episodes)
        print(f"\n{args.dataset}, first {args.dataset_episodes} episodes, one item (the same from both): "
              f"{from_files:.1f} ms from its files, {in_memory:.1f} ms held in memory")


if __name__ == "__main__":
    main()
