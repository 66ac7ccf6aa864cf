"""Kill a recording with SIGKILL at random points and count the episodes its log says it kept but lost.

Each trial records a finished first run (2 episodes), then starts a collection of the whole plan
in a subprocess and SIGKILLs it at a seeded random point: inside an episode (the k-th frame added),
between episodes (before the k-th episode is played), inside LeRobot's finalize (data written,
episode table not yet), inside the commit record's write, or after a random delay. It then checks
that every episode the log keeps reads back from the dataset (``open_training_dataset`` and a
plain ``LeRobotDataset``, its actions those the log's spec produces), that the first run's
episodes are all there, and that a re-run records exactly the planned episodes, once each.
Episodes are synthetic (tiny two-camera video, a few frames), so only the recording is tested.

    python benchmarks/fault_injection.py --trials 20 [--seed 0 --episodes 6 --commit-every 2]
"""

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase

from hvla.data.synthetic import synthetic_rollout

REPO = Path(__file__).resolve().parents[1]
SIZE, LENGTH = 32, 6
#: Where a trial can kill the recorder; "timer" is the parent's kill after a random delay.
KILL_POINTS = ("frame", "between", "finalize", "commit", "timer")


@dataclass(frozen=True)
class SyntheticEpisodes:
    """An episode runner factory whose rollouts are a pure function of the spec (no simulation)."""

    def __call__(self):
        return spec_rollout


def spec_rollout(spec) -> TensorDictBase:
    """The synthetic rollout of a plan's spec: a pure function of its seed and health."""
    return synthetic_rollout(LENGTH, SIZE, spec.seed, health=spec.health)


def plan(episodes: int):
    from hvla.data.collection import random_plan

    return random_plan(episodes, seed=1)


# -- the recorder (a child process) ------------------------------------------------------------
def _kill_self() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _arm(kill: str, count: int) -> None:
    """Make this process SIGKILL itself at the ``count``-th time it reaches the point ``kill``."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.dataset_writer import DatasetWriter

    from hvla.data import commits

    reached = [0]

    def trip() -> None:
        reached[0] += 1
        if reached[0] == count:
            _kill_self()

    if kill == "frame":
        add_frame = LeRobotDataset.add_frame
        LeRobotDataset.add_frame = lambda self, frame: (trip(), add_frame(self, frame))[1]
    elif kill == "between":
        global spec_rollout
        play = spec_rollout
        spec_rollout = lambda spec: (trip(), play(spec))[1]  # noqa: E731
    elif kill == "finalize":

        def finalize(self) -> None:
            self.flush_pending_videos()
            self.close_writer()
            trip()
            self._meta.finalize()
            self._finalized = True

        DatasetWriter.finalize = finalize
    elif kill == "commit":
        write = commits._write_durably

        def write_durably(path: Path, content: bytes) -> None:
            if path.name == commits.COMMIT_NAME:
                with open(path.with_name(path.name + ".partial"), "wb") as handle:
                    handle.write(content[: len(content) // 2])
                trip()
            write(path, content)

        commits._write_durably = write_durably


def record(root: Path, episodes: int, commit_every: int) -> None:
    """Collect the first ``episodes`` of the plan into ``root`` (what the killed child runs)."""
    from hvla.data import EpisodeWriter, RecordingConfig, Source
    from hvla.data.collection import collect

    config = RecordingConfig(root, image_size=(SIZE, SIZE), commit_every=commit_every)
    with EpisodeWriter(config) as writer:
        collect(plan(episodes), writer, SyntheticEpisodes(), Source.SCRIPTED)


def _child_main(args: argparse.Namespace) -> None:
    import datasets

    datasets.disable_progress_bars()
    if args.kill is not None:
        kind, count = args.kill.split(":")
        _arm(kind, int(count))
    record(Path(args.root), args.episodes, args.commit_every)


# -- the trials ----------------------------------------------------------------------------------
def run_recorder(root: Path, episodes: int, commit_every: int, kill: str | None = None, timeout: float = 300):
    """Run the recorder in a subprocess; ``kill`` is "point:count" or "timer:seconds"."""
    command = [sys.executable, str(Path(__file__).resolve()), "--child", str(root), "--episodes", str(episodes)]
    command += ["--commit-every", str(commit_every)]
    delay = None
    if kill is not None and kill.startswith("timer:"):
        delay = float(kill.split(":")[1])
    elif kill is not None:
        command += ["--kill", kill]
    environment = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    child = subprocess.Popen(command, cwd=REPO, env=environment, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        if delay is not None:
            try:
                child.wait(delay)
            except subprocess.TimeoutExpired:
                child.send_signal(signal.SIGKILL)
        _, stderr = child.communicate(timeout=timeout)
    finally:
        if child.poll() is None:
            child.kill()
    return child.returncode, stderr.decode(errors="replace")


@dataclass
class TrialResult:
    kill: str
    killed: bool
    logged: int
    lost: int
    first_run_lost: int
    rerun_episodes: int
    planned: int

    @property
    def ok(self) -> bool:
        return self.lost == 0 and self.first_run_lost == 0 and self.rerun_episodes == self.planned


def check_logged_episodes(root: Path) -> tuple[int, int]:
    """(episodes the log keeps, how many of them do not read back as their spec's rollout)."""
    from lerobot.datasets import LeRobotDataset

    from hvla.data import DEFAULT_REPO_ID, open_training_dataset
    from hvla.data.collection import EpisodeSpec
    from hvla.data.commits import committed_log
    from hvla.data.configuration import video_backend

    logged = committed_log(root)
    if not logged:
        return 0, 0
    training = open_training_dataset(root)
    plain = LeRobotDataset(DEFAULT_REPO_ID, root=root, video_backend=video_backend())
    lost = 0
    for entry in logged:
        spec = EpisodeSpec(**{**entry["spec"], "health": tuple(entry["spec"]["health"])})
        index = entry["episode"]
        if index is None or index >= plain.num_episodes:
            lost += 1
            continue
        first = int(plain.meta.episodes[index]["dataset_from_index"])
        last = int(plain.meta.episodes[index]["dataset_to_index"]) - 1
        expected = spec_rollout(spec)["action"]
        frames = [plain[first], plain[last], training[last]]
        if (
            last - first + 1 != LENGTH
            or not torch.equal(frames[0]["action"], expected[0])
            or not torch.equal(frames[1]["action"], expected[-1])
            or frames[2]["observation.images.wrist"].shape != (3, SIZE, SIZE)
        ):
            lost += 1
    return len(logged), lost


def trial(root: Path, rng: random.Random, episodes: int, commit_every: int, kill: str | None = None) -> TrialResult:
    """One trial in the empty folder ``root``; ``kill`` defaults to a random point of :data:`KILL_POINTS`."""
    from hvla.data.commits import committed_log

    first_run = 2
    code, stderr = run_recorder(root, first_run, commit_every)
    if code != 0:
        raise RuntimeError(f"the first run failed:\n{stderr[-3000:]}")
    first_entries = committed_log(root)
    if kill is None:
        point = rng.choice(KILL_POINTS)
        count = {
            "frame": rng.randint(1, (episodes - first_run) * LENGTH),
            "between": rng.randint(1, episodes - first_run),
            "finalize": rng.randint(1, max(1, (episodes - first_run) // commit_every)),
            "commit": rng.randint(1, max(1, (episodes - first_run) // commit_every)),
        }.get(point)
        kill = f"{point}:{count}" if count is not None else f"timer:{rng.uniform(2.0, 12.0):.1f}"
    code, stderr = run_recorder(root, episodes, commit_every, kill)
    killed = code == -signal.SIGKILL
    if not killed and code != 0:
        raise RuntimeError(f"the killed run failed otherwise ({code}):\n{stderr[-3000:]}")
    logged, lost = check_logged_episodes(root)
    kept = {json.dumps(entry["spec"]) for entry in committed_log(root)}
    first_run_lost = sum(json.dumps(entry["spec"]) not in kept for entry in first_entries)
    code, stderr = run_recorder(root, episodes, commit_every)
    if code != 0:
        raise RuntimeError(f"the re-run failed:\n{stderr[-3000:]}")
    return TrialResult(kill, killed, logged, lost, first_run_lost, recorded_once(root), episodes)


def recorded_once(root: Path) -> int:
    """Episodes in the dataset if each planned spec is there exactly once, else -1."""
    from hvla.data import read_episode_metadata
    from hvla.data.commits import committed_log

    table = read_episode_metadata(root)
    log = committed_log(root)
    specs = [json.dumps(asdict(spec)) for spec in plan(len(log))]
    if sorted(json.dumps(entry["spec"]) for entry in log) != sorted(specs) or len(table) != len(log):
        return -1
    return len(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=6, help="planned episodes per trial (>= 3)")
    parser.add_argument("--commit-every", type=int, default=2)
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--kill", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        args.root = args.child
        _child_main(args)
        return
    if args.episodes < 3:
        parser.error(f"--episodes must be >= 3 (2 in the first run, then more), got {args.episodes}")
    if args.trials < 1 or args.commit_every < 1:
        parser.error("--trials and --commit-every must be >= 1")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    rng = random.Random(args.seed)
    results = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for number in range(args.trials):
            result = trial(Path(tmp) / f"trial{number}", rng, args.episodes, args.commit_every)
            results.append(result)
            print(
                f"trial {number:2d}: kill at {result.kill:<14} killed={result.killed!s:<5} logged={result.logged} "
                f"lost={result.lost} first-run lost={result.first_run_lost} re-run episodes={result.rerun_episodes}/{args.episodes}",
                flush=True,
            )
    kinds = sorted({result.kill.split(":")[0] for result in results})
    print(
        f"{len(results)} trials ({', '.join(kinds)}), {sum(r.killed for r in results)} killed mid-run: "
        f"{sum(r.logged for r in results)} logged episodes checked, {sum(r.lost for r in results)} lost, "
        f"{sum(r.first_run_lost for r in results)} of finished runs lost, "
        f"{sum(not r.ok for r in results)} trials failed; {time.perf_counter() - start:.0f} s"
    )


if __name__ == "__main__":
    main()
