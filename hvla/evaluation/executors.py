"""Where episode jobs run: in-process, a local process pool, submitit (Slurm or local) or Ray.

Every executor turns ``submit(fn, job)`` into a ``concurrent.futures.Future``; :func:`run_jobs`
keeps ``executor.slots`` jobs in flight and yields results as they finish (or in submission
order), so the caller records each job as soon as it is done (and a re-run resumes from there).
The function and its job are picklable (evaluation: :func:`hvla.evaluation.runner.run_job` of an
:class:`~hvla.evaluation.runner.EvalJob`; data collection: :func:`hvla.agents.episodes.play_job`
of an :class:`~hvla.agents.episodes.EpisodeJob`), and each worker builds its own env and policy,
once per process: the scripted expert reads its env's simulation, so it must run in the
worker's process.

- ``inline``: in this process, one job at a time (debugging, tests).
- ``process`` (default): ``workers`` spawned processes on this machine, which exit when this
  process dies (even by SIGKILL), so no worker is left blocked on its job pipe. A process pool beats a
  ``ParallelEnv`` feeding one batched policy here: with 2 x 128 px cameras a 2-worker
  ``ParallelEnv`` steps no faster than one env (``benchmarks/env_throughput.py``), while
  independent workers share no images and scale with cores.
- ``submitit``: one submitit job per evaluation job, at most ``workers`` at a time, on Slurm
  (``submitit_cluster="slurm"``, or ``None`` to let submitit pick Slurm when present) or as
  local subprocesses (``"local"``). Options such as ``slurm_partition=dev`` or
  ``timeout_min=240`` go to ``executor.update_parameters``; logs and pickles go under
  ``folder``. The output directory must be on a file system the nodes share.
- ``ray``: Ray tasks of one CPU each, at most ``workers`` at a time, on a running cluster
  (``ray_address="auto"`` or ``ray://host:10001``) or, without an address, on a local Ray
  started here with ``workers`` CPUs. ``pip install ray`` first (an optional dependency); the
  nodes need hvla installed.

These are the engines TorchRL's distributed collectors build on; the jobs here are lists of
fixed episodes rather than a collector's stream of frames, because every grid cell must play
exactly its own init states and seeds.
"""

import collections
import concurrent.futures
import importlib.util
import multiprocessing
import os
import threading
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

EXECUTORS: tuple[str, ...] = ("inline", "process", "submitit", "ray")


class Executor:
    """Runs ``fn(job)`` somewhere and returns a Future; ``slots`` jobs should be in flight at once."""

    slots: int = 1

    def submit(self, fn: Callable[[Any], Any], job: Any) -> concurrent.futures.Future:
        raise NotImplementedError

    def close(self, cancel: bool = False) -> None:
        """Release the workers; ``cancel`` drops jobs not yet finished."""


class InlineExecutor(Executor):
    """Runs each job in this process when it is submitted."""

    def submit(self, fn: Callable[[Any], Any], job: Any) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        try:
            future.set_result(fn(job))
        except Exception as err:  # delivered by future.result(), as from a worker
            future.set_exception(err)
        return future


class ProcessExecutor(Executor):
    """A pool of ``workers`` spawned processes (spawn: no inherited MuJoCo or EGL state) that
    exit with this process."""

    def __init__(self, workers: int) -> None:
        self.slots = 2 * workers  # one queued behind each running job keeps the workers busy
        self.pool = concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"), initializer=exit_with_parent
        )

    def submit(self, fn: Callable[[Any], Any], job: Any) -> concurrent.futures.Future:
        return self.pool.submit(fn, job)

    def close(self, cancel: bool = False) -> None:
        self.pool.shutdown(wait=not cancel, cancel_futures=cancel)


def exit_with_parent() -> None:
    """In a spawned worker: exit as soon as the parent process dies, however it died.

    A daemon thread blocks on the parent's sentinel (a pipe the OS closes when the parent exits),
    so it costs nothing while the parent lives and cannot miss its death. ``prctl(PR_SET_PDEATHSIG)``
    would be Linux-only and fires when the parent's *thread* that started the worker exits.
    """
    parent = multiprocessing.parent_process()
    if parent is None:
        raise RuntimeError("exit_with_parent runs in a worker started by multiprocessing")

    def wait_then_exit() -> None:
        parent.join()
        os._exit(1)

    threading.Thread(target=wait_then_exit, name="exit-with-parent", daemon=True).start()


class SubmititExecutor(Executor):
    """submitit jobs (Slurm or local subprocesses), ``workers`` at a time; a thread waits on each."""

    def __init__(self, workers: int, folder: Path, cluster: str | None = None, parameters: dict | None = None) -> None:
        if importlib.util.find_spec("submitit") is None:
            raise ModuleNotFoundError("the submitit executor needs submitit: pip install submitit")
        if cluster == "debug":
            raise ValueError("submitit's debug executor runs jobs only when asked for results: use --executor inline")
        import submitit

        self.slots = workers
        self.executor = submitit.AutoExecutor(folder=folder, cluster=cluster)
        # submitit's local jobs are killed after 2 minutes unless told otherwise.
        self.executor.update_parameters(**{"timeout_min": 24 * 60, "cpus_per_task": 1, **(parameters or {})})
        self.waiters = concurrent.futures.ThreadPoolExecutor(workers)
        self.jobs: list = []

    def submit(self, fn: Callable[[Any], Any], job: Any) -> concurrent.futures.Future:
        submitted = self.executor.submit(fn, job)
        self.jobs.append(submitted)
        return self.waiters.submit(submitted.result)

    def close(self, cancel: bool = False) -> None:
        if cancel:
            for job in self.jobs:
                if not job.done():
                    job.cancel(check=False)
        self.waiters.shutdown(wait=not cancel, cancel_futures=cancel)


class RayExecutor(Executor):
    """Ray tasks of one CPU each, ``workers`` at a time, on the cluster at ``address`` or a local Ray."""

    def __init__(self, workers: int, address: str | None = None) -> None:
        if importlib.util.find_spec("ray") is None:
            raise ModuleNotFoundError("the ray executor needs Ray: pip install ray")
        import ray

        self.ray = ray
        self.started_here = not ray.is_initialized()
        if self.started_here:
            ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False)
        self.slots = workers
        self.refs: list = []
        self._remote: dict[Callable, Any] = {}

    def submit(self, fn: Callable[[Any], Any], job: Any) -> concurrent.futures.Future:
        if fn not in self._remote:
            self._remote[fn] = self.ray.remote(num_cpus=1)(fn)
        ref = self._remote[fn].remote(job)
        self.refs.append(ref)
        return ref.future()

    def close(self, cancel: bool = False) -> None:
        if cancel:
            for ref in self.refs:
                self.ray.cancel(ref, force=True)
        if self.started_here:
            self.ray.shutdown()


def make_executor(
    name: str,
    workers: int,
    folder: Path,
    submitit_cluster: str | None = None,
    submitit_parameters: dict | None = None,
    ray_address: str | None = None,
) -> Executor:
    """The executor called ``name`` (one of :data:`EXECUTORS`) with ``workers`` workers."""
    if name not in EXECUTORS:
        raise ValueError(f"unknown executor {name!r}; choose one of {list(EXECUTORS)}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if name == "inline":
        return InlineExecutor()
    if name == "process":
        return ProcessExecutor(workers)
    if name == "submitit":
        return SubmititExecutor(workers, Path(folder), submitit_cluster, submitit_parameters)
    return RayExecutor(workers, ray_address)


def run_jobs(
    executor: Executor, fn: Callable[[Any], Any], jobs: Iterable[Any], ordered: bool = False
) -> Iterator[tuple[Any, Any]]:
    """Yield ``(job, fn(job))`` as jobs finish (in the order of ``jobs`` if ``ordered``),
    ``executor.slots`` in flight; a job's error is raised here."""
    pending = iter(jobs)
    in_flight: dict[concurrent.futures.Future, Any] = {}
    order: collections.deque[concurrent.futures.Future] = collections.deque()

    def refill() -> None:
        while len(in_flight) < executor.slots:
            job = next(pending, None)
            if job is None:
                return
            future = executor.submit(fn, job)
            in_flight[future] = job
            if ordered:
                order.append(future)

    refill()
    while in_flight:
        if ordered:
            finished = [order.popleft()]
        else:
            finished, _ = concurrent.futures.wait(in_flight, return_when=concurrent.futures.FIRST_COMPLETED)
        for future in finished:
            job = in_flight.pop(future)
            yield job, future.result()
        refill()
