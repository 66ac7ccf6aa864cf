"""Recording and reading episodes as LeRobot v3 datasets.

Features of a recorded frame (cameras are stored (H, W, 3), read back as float CHW in [0, 1]):
``observation.images.agentview``, ``observation.images.wrist`` (video, or PNG images),
``observation.state`` (8), ``observation.health`` (7), ``observation.joint_pos`` and
``observation.joint_vel`` (7, the arm's joint angles and velocities), ``action`` (7), the task string, and
per-frame constant episode metadata: ``meta.task_id``, ``meta.init_state_id``,
``meta.init_health`` (7, health at the first step), ``meta.degraded_joint`` (0..6,
``HEALTHY`` = -1, ``SEVERAL_JOINTS`` = -2), ``meta.weakness``, ``meta.source`` (``Source``:
0 scripted, 1 teleop, 2 policy, 3 expert-labelled) and ``meta.success``; per frame,
``action_executed`` (False where a DAgger rollout's policy chose the executed action: chunk
targets of ``open_training_dataset`` stop before such a step).

``meta/stats.json`` holds exact quantiles for state, health and action (see ``hvla.data.stats``).

A LeRobot dataset hvla did not record reads through a ``FeatureMap`` (``FeatureMap.libero()`` for
LeRobot's LIBERO datasets): its features renamed to these, its gripper in hvla's convention, health
ones where it has none.
"""

from hvla.data.configuration import DEFAULT_REPO_ID, FeatureMap, RecordingConfig
from hvla.data.features import (
    ACTION_EXECUTED,
    CAMERA_FEATURES,
    HEALTHY,
    OBS_HEALTH,
    OBS_JOINT_POS,
    OBS_JOINT_VEL,
    SEVERAL_JOINTS,
    EpisodeMetadata,
    Source,
    dataset_features,
)
from hvla.data.reading import (
    POLICY_FEATURES,
    DataInMemory,
    TrainingDataset,
    batch_to_tensordict,
    concat_datasets,
    dataset_parts,
    hold_out_episodes,
    keep_data_in_memory,
    make_dataloader,
    open_training_dataset,
    read_episode_metadata,
)
from hvla.data.stats import (
    QUANTILE_FEATURES,
    compute_exact_quantiles,
    dataset_quantile_stats,
    load_quantile_stats,
    write_exact_quantiles,
)
from hvla.data.writer import EpisodeWriter

__all__ = [
    "ACTION_EXECUTED",
    "CAMERA_FEATURES",
    "DEFAULT_REPO_ID",
    "HEALTHY",
    "OBS_HEALTH",
    "OBS_JOINT_POS",
    "OBS_JOINT_VEL",
    "POLICY_FEATURES",
    "QUANTILE_FEATURES",
    "SEVERAL_JOINTS",
    "DataInMemory",
    "TrainingDataset",
    "batch_to_tensordict",
    "concat_datasets",
    "dataset_parts",
    "hold_out_episodes",
    "keep_data_in_memory",
    "EpisodeMetadata",
    "EpisodeWriter",
    "FeatureMap",
    "RecordingConfig",
    "Source",
    "compute_exact_quantiles",
    "dataset_quantile_stats",
    "dataset_features",
    "load_quantile_stats",
    "make_dataloader",
    "open_training_dataset",
    "read_episode_metadata",
    "write_exact_quantiles",
]
