"""The worker side: play a job's episodes with one agent and return their records.

:func:`run_job` is what every executor ships to its workers (a module-level function of
picklable arguments). A worker process keeps its :class:`EpisodeRunner` (envs, loaded policy)
between jobs of the same agent, so a process pool or Ray worker builds them once.
"""

import atexit
import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.utils.io_utils import write_video
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Compose, InitTracker, Transform, TransformedEnv

from hvla.agents.episodes import play
from hvla.envs import DegradedArmEnv, EnvBackend, FailureOnset
from hvla.evaluation.agents import Agent
from hvla.evaluation.grid import EvalEpisode
from hvla.evaluation.records import EpisodeRecord
from hvla.keys import CAMERAS, image_key

#: Control rate of the env (frames per second of the videos).
CONTROL_HZ = 20


@dataclass(frozen=True)
class EvalJob:
    """Episodes for one agent; ``video_paths[i]`` (or None) is where episode i's mp4 goes."""

    agent: Agent
    episodes: tuple[EvalEpisode, ...]
    video_paths: tuple[str | None, ...]
    max_episode_steps: int
    backend: EnvBackend = EnvBackend()


class EpisodeRunner:
    """Plays episodes of one agent: one base env per camera set, one env view per onset schedule.

    Health comes with the reset TensorDict (static conditions) or from a
    :class:`~hvla.envs.FailureOnset` transform (mid-episode onset); the views over a base env
    live as long as the runner (dropping a TorchRL wrapper closes the env it wraps).
    """

    def __init__(
        self,
        agent: Agent,
        max_episode_steps: int,
        backend: EnvBackend = EnvBackend(),
        observers: Callable[[], list[Transform]] = list,
    ) -> None:
        """``observers`` makes the transforms that add what the agent does not read to every rollout
        (e.g. ``PrivilegedState`` for :mod:`~hvla.evaluation.outcomes`), one set per env view."""
        torch.set_num_threads(1)  # one core per worker: parallelism comes from workers
        self.agent, self.max_episode_steps, self.backend = agent, max_episode_steps, backend
        self.observers = observers
        self._bases: dict[tuple, tuple[DegradedArmEnv, TensorDictModuleBase | None]] = {}
        self._views: dict[tuple, TransformedEnv] = {}

    def _env_and_policy(self, episode: EvalEpisode, video: bool) -> tuple[TransformedEnv, TensorDictModuleBase]:
        cameras = self.agent.cameras or (CAMERAS if video else ())
        # A video needs every frame; otherwise render only when the policy looks.
        render_every = 1 if video else self.agent.render_every
        base_key = (cameras, render_every)
        if base_key not in self._bases:
            base = self.backend.make_env(
                cameras=cameras,
                image_size=self.agent.image_size,
                max_episode_steps=self.max_episode_steps,
                render_every=render_every,
            )
            # Closed at exit in worker processes that keep their runner. Another library's EGL set-up
            # (robosuite's, made later) may terminate the display first; then the OS frees the rest.
            atexit.register(_close_at_exit, base)
            self._bases[base_key] = (base, None)
        base, policy = self._bases[base_key]
        condition = episode.condition
        view_key = (base_key, None if condition.onset_step is None else (condition.health, condition.onset_step))
        if view_key not in self._views:
            transforms = [*self.agent.env_transforms(), *self.observers(), InitTracker()]
            if condition.onset_step is not None:
                transforms.insert(-1, FailureOnset(after=condition.health, onset_step=condition.onset_step))
            self._views[view_key] = TransformedEnv(base, Compose(*transforms))
        env = self._views[view_key]
        if policy is None:
            policy = self.agent.build(env)
            self._bases[base_key] = (base, policy)
        return env, policy

    def rollout(self, episode: EvalEpisode, filmed: bool = False) -> TensorDictBase:
        """Play ``episode`` (seeded) until its first success or the episode limit; ``filmed`` renders both cameras."""
        env, policy = self._env_and_policy(episode, filmed)
        env.set_seed(episode.seed)
        torch.manual_seed(episode.seed)
        return play(env, policy, episode, self.max_episode_steps)

    def run(self, episode: EvalEpisode, video_path: str | None = None) -> EpisodeRecord:
        """Play ``episode`` and return its record; write its mp4 to ``video_path`` if given."""
        start, cpu_start = time.perf_counter(), time.process_time()
        rollout = self.rollout(episode, filmed=video_path is not None)
        wall_time, cpu_time = time.perf_counter() - start, time.process_time() - cpu_start
        if video_path is not None:
            write_rollout_video(rollout, Path(video_path))
        success = bool(rollout["next", "success"].any())
        return EpisodeRecord.of(self.agent.name, episode, success, rollout.shape[0], wall_time, cpu_time)

    def close(self) -> None:
        for base, _ in self._bases.values():
            base.close(raise_if_closed=False)
        self._bases.clear()
        self._views.clear()


def _close_at_exit(env: DegradedArmEnv) -> None:
    with contextlib.suppress(Exception):
        env.close(raise_if_closed=False)


def write_rollout_video(rollout: TensorDictBase, path: Path, cameras: tuple[str, ...] = CAMERAS) -> None:
    """An mp4 of a [T] rollout: the reset frame then every step, its cameras side by side."""
    frames = torch.cat(
        [
            torch.cat([rollout[image_key(camera)][:1], rollout["next", *image_key(camera)]])
            for camera in cameras
        ],
        dim=-1,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    write_video(path, list(frames.permute(0, 2, 3, 1).numpy()), fps=CONTROL_HZ)


_cached: EpisodeRunner | None = None


def run_job(job: EvalJob) -> list[EpisodeRecord]:
    """Play ``job``'s episodes in this process, reusing its runner when the agent, limit and env are the same."""
    global _cached
    key = (job.agent, job.max_episode_steps, job.backend)
    if _cached is None or (_cached.agent, _cached.max_episode_steps, _cached.backend) != key:
        if _cached is not None:
            _cached.close()
        _cached = EpisodeRunner(*key)
    return [_cached.run(episode, video) for episode, video in zip(job.episodes, job.video_paths, strict=True)]
