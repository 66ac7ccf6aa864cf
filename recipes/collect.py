"""Record episodes of the degraded arm into a local LeRobot v3 dataset.

    python recipes/collect.py                                  # the paper's plan with the expert
    python recipes/collect.py --plan grid --episodes-per-cell 20 --root outputs/data/grid
    python recipes/collect.py --plan random --episodes 2000 --max-joints 3
    python recipes/collect.py --plan healthy --episodes-per-task 50 --keep-only-successful
    python recipes/collect.py --plan healthy --episodes-per-task 30 --execution-noise 0.3   # DART noise, expert labels
    python recipes/collect.py --policy checkpoints/base --plan healthy   # source = policy
    python recipes/collect.py --backend libero --plan healthy --root outputs/data/libero_healthy   # LIBERO-Spatial

Plans (see hvla/data/collection.py): ``paper`` (every joint x weakness level, 2 episodes each,
plus 50 healthy), ``grid`` (task x joint x level x N), ``random`` (random single- or multi-joint
health), ``healthy`` (N per task). Re-running the same command resumes: episodes already in
``<root>/collection_log.jsonl`` are skipped. Ctrl-C or ``kill`` leaves a dataset that opens.
"""

import argparse
import signal
import sys
import time
from pathlib import Path

import hvla  # noqa: F401  (headless rendering)
from hvla.data import EpisodeWriter, RecordingConfig, Source
from hvla.data.collection import EpisodeSpec, collect, grid_plan, healthy_plan, paper_plan, random_plan, with_execution_noise
from hvla.envs import EnvBackend
from hvla.agents.episodes import ExpertEpisodes, PolicyEpisodes


def build_plan(args: argparse.Namespace) -> list[EpisodeSpec]:
    if args.plan == "paper":
        plan = paper_plan()
    elif args.plan == "grid":
        plan = grid_plan(args.episodes_per_cell)
    elif args.plan == "random":
        plan = random_plan(args.episodes, args.max_joints, seed=args.seed)
    else:
        plan = healthy_plan(args.episodes_per_task)
    return with_execution_noise(plan, args.execution_noise)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path("outputs/data/expert_paper"))
    parser.add_argument("--plan", choices=["paper", "grid", "random", "healthy"], default="paper")
    parser.add_argument("--episodes-per-cell", type=int, default=2)
    parser.add_argument("--episodes-per-task", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=500, help="random plan size")
    parser.add_argument("--max-joints", type=int, default=1, help="random plan: up to this many degraded joints")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", type=Path, default=None, help="record a checkpoint's rollouts instead of the expert's")
    parser.add_argument("--health-blind", action="store_true", help="the expert ignores health when planning")
    parser.add_argument("--keep-only-successful", action="store_true")
    parser.add_argument(
        "--execution-noise", type=float, default=0.0,
        help="expert only: DART noise std on the executed actions (action units); the recorded actions stay the expert's",
    )
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--images", action="store_true", help="store PNG images instead of video")
    parser.add_argument("--workers", type=int, default=1)
    EnvBackend.add_arguments(parser)
    args = parser.parse_args()
    backend = EnvBackend.from_args(args)
    if args.policy is not None and args.execution_noise:
        parser.error("--execution-noise perturbs the scripted expert's execution; it does not apply to --policy")
    # A `kill` (SIGTERM) unwinds like Ctrl-C, so the writer still finalizes the dataset.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))

    if args.policy is not None:
        factory, source = PolicyEpisodes(args.policy, args.image_size, backend), Source.POLICY
    else:
        factory, source = ExpertEpisodes(not args.health_blind, args.image_size, backend=backend), Source.SCRIPTED
    config = RecordingConfig(
        root=args.root,
        image_size=(args.image_size, args.image_size),
        use_videos=not args.images,
        keep_only_successful=args.keep_only_successful,
    )
    plan = build_plan(args)
    start = time.perf_counter()
    with EpisodeWriter(config) as writer:
        counts = collect(plan, writer, factory, source, args.workers)
        total = writer.num_episodes
    elapsed = time.perf_counter() - start
    played = counts["saved"] + counts["discarded"]
    print(
        f"{args.plan} plan: {played} episodes played ({counts['successful']} successful), {counts['saved']} saved, "
        f"{counts['discarded']} discarded, {counts['skipped']} already done; {total} episodes in {args.root}"
    )
    if played:
        print(f"{played / elapsed:.2f} episodes/s ({elapsed:.0f} s, {args.workers} worker(s))")


if __name__ == "__main__":
    main()
