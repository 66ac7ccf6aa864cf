"""What produces episodes: the scripted expert, episode sources built on it and on policy checkpoints,
and teleoperation (:mod:`hvla.agents.teleop`, with the ``teleop`` extra)."""

from hvla.agents.episodes import (
    EpisodeStart,
    ExpertEpisodes,
    ExpertLabelledEpisodes,
    PolicyEpisodes,
    PolicyFirstEpisodes,
    play,
    run_parallel,
)
from hvla.agents.expert import ExpertConfig, ExpertPolicy, ScriptedExpert, expert_version

__all__ = [
    "EpisodeStart",
    "ExpertConfig",
    "ExpertEpisodes",
    "ExpertLabelledEpisodes",
    "ExpertPolicy",
    "PolicyEpisodes",
    "PolicyFirstEpisodes",
    "ScriptedExpert",
    "expert_version",
    "play",
    "run_parallel",
]
