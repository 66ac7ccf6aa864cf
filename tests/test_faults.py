"""Fault injection: processes killed with SIGKILL at chosen points, and what survives them.

Sections: recording (``hvla.data`` commits), worker pools (``hvla.evaluation.executors``).
"""

import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hvla.data.commits import committed_log

REPO = Path(__file__).resolve().parents[1]


def load_benchmark(name: str):
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# -- recording ---------------------------------------------------------------------------------
def test_a_recording_killed_anywhere_keeps_every_logged_episode_and_a_rerun_completes_the_plan(tmp_path):
    """A finished run, then the plan's run killed inside an episode, between episodes and inside
    finalize in turn: after each kill every episode the log keeps reads back as its spec's rollout
    and the finished run's episodes are all there; a last run records each planned episode once."""
    faults = load_benchmark("fault_injection")
    root, planned, commit_every = tmp_path / "dataset", 7, 2
    assert faults.run_recorder(root, 2, commit_every)[0] == 0
    finished = committed_log(root)
    for kill in (f"frame:{faults.LENGTH + 3}", "between:2", "finalize:1"):
        code, stderr = faults.run_recorder(root, planned, commit_every, kill)
        assert code == -signal.SIGKILL, f"the recorder was not killed at {kill}:\n{stderr[-2000:]}"
        logged, lost = faults.check_logged_episodes(root)
        assert lost == 0 and logged >= len(finished)
        assert committed_log(root)[: len(finished)] == finished
    code, stderr = faults.run_recorder(root, planned, commit_every)
    assert code == 0, stderr[-2000:]
    assert faults.recorded_once(root) == planned
    assert faults.check_logged_episodes(root) == (planned, 0)


# -- worker pools ------------------------------------------------------------------------------
POOL_PARENT = """
import time
from hvla.evaluation.executors import ProcessExecutor
executor = ProcessExecutor(2)
assert [executor.submit(abs, -job).result() for job in range(4)] == [0, 1, 2, 3]
print("ready", flush=True)
time.sleep(600)
"""


def _children(pid: int) -> list[int]:
    return [int(child) for task in Path(f"/proc/{pid}/task").iterdir() for child in (task / "children").read_text().split()]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads child processes from /proc")
def test_pool_workers_exit_when_their_parent_is_killed():
    parent = subprocess.Popen(
        [sys.executable, "-c", POOL_PARENT], cwd=REPO, stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    try:
        assert parent.stdout.readline().strip() == "ready"
        workers = _children(parent.pid)  # the pool's workers (and multiprocessing's resource tracker)
        assert len(workers) >= 2 and all(_alive(pid) for pid in workers)
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    deadline = time.monotonic() + 60  # generous: the workers only have to notice
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    survivors = [pid for pid in workers if _alive(pid)]
    for pid in survivors:
        os.kill(pid, signal.SIGKILL)
    assert not survivors, f"pool workers {survivors} outlived their killed parent"
