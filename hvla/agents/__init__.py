"""What produces episodes: the scripted expert, episode sources built on it and on policy checkpoints,
and teleoperation (:mod:`hvla.agents.teleop`, with the ``teleop`` extra)."""

from hvla.agents.episodes import (
    EpisodeJob,
    EpisodeRunnerFactory,
    EpisodeStart,
    ExpertEpisodes,
    ExpertLabelledEpisodes,
    PolicyEpisodes,
    PolicyFirstEpisodes,
    ProprioEpisodes,
    play,
    play_job,
)
from hvla.agents.expert import ExpertConfig, ExpertPolicy, ScriptedExpert, expert_version

__all__ = [
    "EpisodeJob",
    "EpisodeRunnerFactory",
    "EpisodeStart",
    "ExpertConfig",
    "ExpertEpisodes",
    "ProprioEpisodes",
    "ExpertLabelledEpisodes",
    "ExpertPolicy",
    "PolicyEpisodes",
    "PolicyFirstEpisodes",
    "ScriptedExpert",
    "expert_version",
    "play",
    "play_job",
]
