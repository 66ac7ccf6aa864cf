"""Reading datasets: training view with action chunks (of hvla's datasets and, through a ``FeatureMap``,
of LeRobot datasets hvla did not record), DataLoader, per-episode metadata table."""

import math
import warnings
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as pa_ds
import torch
from lerobot.datasets import LeRobotDataset, video_utils
from lerobot.datasets.io_utils import load_info, load_tasks
from lerobot.processor.rename_processor import RenameObservationsProcessorStep
from lerobot.utils.constants import ACTION, DEFAULT_FEATURES, OBS_STATE
from tensordict import NonTensorStack, TensorDict
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Subset
from torchvision.transforms.v2 import Resize

from hvla.agents.planner import GRIPPER_OPEN
from hvla.data.commits import check_finalized, recover
from hvla.data.configuration import DEFAULT_REPO_ID, FeatureMap, video_backend
from hvla.data.features import (
    ACTION_EXECUTED,
    CAMERA_FEATURES,
    HEALTHY,
    META_DEGRADED_JOINT,
    META_INIT_HEALTH,
    META_INIT_STATE_ID,
    META_SOURCE,
    META_SUCCESS,
    META_TASK_ID,
    META_WEAKNESS,
    OBS_HEALTH,
    POLICY_FEATURES,
    STEP_KEYS,
    Source,
)
from hvla.data.relabel import GRIPPER_DIM, EarlierRelease, earlier_release_frames
from hvla.health import NUM_JOINTS
from hvla.keys import ACTION_DIM, ACTION_IS_PAD_KEY, CHUNK_SIZE, INSTRUCTION_KEY

_EPISODE_COLUMNS: dict[str, str] = {
    META_TASK_ID: "task_id",
    META_INIT_STATE_ID: "init_state_id",
    META_INIT_HEALTH: "init_health",
    META_DEGRADED_JOINT: "degraded_joint",
    META_WEAKNESS: "weakness",
    META_SOURCE: "source",
    META_SUCCESS: "success",
}


def open_training_dataset(
    root: str | Path,
    chunk_size: int = CHUNK_SIZE,
    repo_id: str = DEFAULT_REPO_ID,
    features: FeatureMap | None = None,
    successful_only: bool = False,
    release: EarlierRelease | None = None,
    **dataset_kwargs: Any,
) -> "TrainingDataset":
    """A local dataset whose items carry ``POLICY_FEATURES``, ``action`` (chunk_size, 7) and ``action_is_pad``.

    ``features`` says how a dataset hvla did not record reads (default: hvla's own names).
    ``successful_only`` reads only the episodes whose ``meta.success`` is true (a dataset without
    that column reads whole; one without a successful episode is a ValueError). ``release`` relabels
    the gripper open just before each release (``hvla.data.relabel.EarlierRelease``; None: as recorded). A dataset
    without ``observation.health`` reads as healthy (ones) and says so in one warning. Chunks are
    padded at the true episode end: LeRobot repeats the last action there and sets
    ``action_is_pad``. Raises ValueError when a feature the policy reads is missing (naming it and
    listing what the dataset has), when the action is not hvla's 7 dims, or for expert-labelled
    episodes recorded without ``action_executed`` (see ``TrainingDataset``).
    """
    features = features or FeatureMap()
    info = load_info(_dataset_root(root))
    sources = {name: features.source(name) for name in POLICY_FEATURES}
    health_is_optional = sources[OBS_HEALTH] == OBS_HEALTH  # an explicitly mapped health feature must exist
    missing = [
        source if source == name else f"{source} (read as {name})"
        for name, source in sources.items()
        if source not in info.features and not (name == OBS_HEALTH and health_is_optional)
    ]
    if missing:
        stored = sorted(name for name in info.features if name not in DEFAULT_FEATURES)
        raise ValueError(
            f"dataset at {root} has no {', '.join(missing)}; it has {stored} (map yours with --data.features.rename_map)"
        )
    action_shape = tuple(info.features[sources[ACTION]]["shape"])
    if action_shape != (ACTION_DIM,):
        raise ValueError(
            f"dataset at {root}: {sources[ACTION]} has shape {action_shape}; hvla's action is ({ACTION_DIM},): "
            "eef delta position, eef delta axis-angle, gripper"
        )
    if sources[OBS_HEALTH] not in info.features:
        warnings.warn(f"dataset at {root} has no {OBS_HEALTH}: every frame reads as healthy (ones)", stacklevel=2)
    window = [step / info.fps for step in range(chunk_size)]
    delta_timestamps = {sources[ACTION]: window}
    if ACTION_EXECUTED in info.features:
        delta_timestamps[ACTION_EXECUTED] = window
    elif META_SOURCE in info.features and (read_episode_metadata(root)["source"] == Source.EXPERT_LABELLED.name.lower()).any():
        raise ValueError(
            f"{root} holds DAgger episodes recorded before hvla stored which frames the policy drove ({ACTION_EXECUTED}); "
            "their chunk targets would repeat the expert's corrections: move the dataset away to record it again"
        )
    if features.image_size is not None:
        if "image_transforms" in dataset_kwargs:
            raise ValueError("pass either image_transforms or a FeatureMap with image_size, not both")
        dataset_kwargs["image_transforms"] = Resize((features.image_size, features.image_size), antialias=True)
    dataset_kwargs.setdefault("video_backend", video_backend())
    if successful_only and META_SUCCESS in info.features:
        if "episodes" in dataset_kwargs:
            raise ValueError("pass either episodes or successful_only, not both")
        dataset_kwargs["episodes"] = _successful_episodes(root)
    dataset = TrainingDataset(repo_id, root=root, delta_timestamps=delta_timestamps, features=features, **dataset_kwargs)
    if release is not None and release.enabled:
        dataset.release_earlier(release)
    return dataset


def _successful_episodes(root: str | Path) -> list[int] | None:
    """The indices of ``root``'s successful episodes; None when all are (the whole dataset reads)."""
    success = read_episode_metadata(root)["success"]
    if not success.any():
        raise ValueError(f"dataset at {root} holds no successful episode ({len(success)} episodes, all failed)")
    return None if success.all() else success.index[success].tolist()


class TrainingDataset(LeRobotDataset):
    """LeRobot's dataset read through a ``FeatureMap``: items and columns carry hvla's feature names
    and gripper convention, ones as health where the dataset has none; and ``action_is_pad`` is also
    set on every chunk step after the first one the env did not execute as recorded
    (``action_executed`` False: a DAgger frame the policy drove).

    There the recorded actions are the expert's reactions to states the policy's own actions
    led to, not a plan the expert would carry out from the chunk's first frame: fitting them as
    one open-loop chunk teaches the policy to repeat a correction for 8 steps. The first step
    (the expert's action at that state, DAgger's label) is always a target. Datasets recorded
    before ``action_executed`` existed keep every step.
    """

    def __init__(self, *args: Any, features: FeatureMap | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.feature_map = features or FeatureMap()
        renames = self.feature_map.rename_map
        pad_renames = {f"{source}_is_pad": f"{target}_is_pad" for source, target in renames.items()}  # a chunk's mask follows it
        self._rename = RenameObservationsProcessorStep({**renames, **pad_renames})  # LeRobot's own renaming step
        self.in_memory: DataInMemory | None = None  # see keep_data_in_memory
        # By absolute frame index: the frames whose gripper reads open (release_earlier) and their episode's last frame.
        self._opened: torch.Tensor | None = None
        self._episode_last: torch.Tensor | None = None

    def _download(self, *args: Any, **kwargs: Any) -> None:
        """Never the hub: LeRobot downloads when the local files do not load."""
        raise FileNotFoundError(f"the dataset at {self.root} does not load from its local files; nothing is downloaded")

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = self._rename.observation(super().__getitem__(index))
        item[ACTION] = self.feature_map.gripper_to_hvla(item[ACTION])
        if OBS_HEALTH not in item:
            item[OBS_HEALTH] = torch.ones(NUM_JOINTS)
        executed = item.pop(ACTION_EXECUTED, None)
        item.pop(f"{ACTION_EXECUTED}_is_pad", None)
        if executed is not None:
            item[ACTION_IS_PAD_KEY] = item[ACTION_IS_PAD_KEY] | ~executed_prefix(executed.reshape(-1).to(torch.bool))
        if self._opened is not None:
            index = int(item["index"])
            rows = (index + torch.arange(len(item[ACTION]))).clamp(max=int(self._episode_last[index]))
            item[ACTION][self._opened[rows], GRIPPER_DIM] = GRIPPER_OPEN
        return item

    def release_earlier(self, rule: EarlierRelease) -> int:
        """Read the gripper open on the frames ``rule`` picks (``hvla.data.relabel``), in every chunk
        from now on; returns how many frames that is."""
        columns = self.hf_dataset.select_columns(["index", "episode_index"]).with_format("torch")[:]
        index, episode = columns["index"].reshape(-1), columns["episode_index"].reshape(-1)
        succeeded = self.column(META_SUCCESS).reshape(-1).bool() if META_SUCCESS in self.hf_dataset.column_names else None
        frames = earlier_release_frames(self.column(ACTION), self.column(OBS_STATE)[:, :3], episode, rule, succeeded)
        size = int(index.max()) + 1
        self._opened = torch.zeros(size, dtype=torch.bool)
        self._opened[index[frames]] = True
        self._episode_last = torch.zeros(size, dtype=torch.long)
        for value in episode.unique():
            in_episode = index[episode == value]
            self._episode_last[in_episode] = in_episode.max()
        return int(frames.sum())

    @property
    def policy_shapes(self) -> dict[str, tuple[int, ...]]:
        """The per-frame shape of each of ``POLICY_FEATURES`` in an item (cameras channel-first, resized)."""
        shapes = {}
        for name in POLICY_FEATURES:
            source = self.feature_map.source(name)
            stored = self.meta.features.get(source)
            shape = (NUM_JOINTS,) if stored is None else tuple(stored["shape"])  # only health may be absent
            if name in CAMERA_FEATURES.values():
                # Stored (H, W, 3) as LeRobot writes (whatever its names say) or (3, H, W); read as (3, H, W).
                height, width = shape[:2] if shape[-1] == 3 else shape[1:]
                size = self.feature_map.image_size
                shape = (3, height, width) if size is None else (3, size, size)
            shapes[name] = shape
        return shapes

    def column(self, name: str) -> torch.Tensor:
        """hvla's vector feature or ``meta.*`` column ``name`` of every frame [N, size], as items read it.

        The action's gripper is in hvla's convention; a dataset without health or episode metadata
        reads as healthy (``observation.health`` ones, ``meta.degraded_joint`` ``HEALTHY``).
        """
        source = self.feature_map.source(name)
        if source in self.hf_dataset.column_names:
            values = self.hf_dataset.select_columns([source]).with_format("torch")[:][source]
            values = values.reshape(len(values), -1)
            return self.feature_map.gripper_to_hvla(values) if name == ACTION else values
        if name == OBS_HEALTH:
            return torch.ones(len(self), NUM_JOINTS)
        if name == META_DEGRADED_JOINT:
            return torch.full((len(self), 1), HEALTHY)
        raise KeyError(f"dataset at {self.root} has no {source}")


class DataInMemory:
    """A ``TrainingDataset``'s camera frames (decoded once, uint8) and chunked columns, held in memory
    and read in place of its videos and its Arrow table.

    LeRobot decodes the frames an item needs from its videos at every read, seeking each time, and
    gathers an action chunk row by row from the Arrow table: on a CPU those two are almost all of
    what reading an item costs. Decoded here by LeRobot's own decoder at the same timestamps, so the
    items are the ones LeRobot reads, bit for bit (tested), and forked DataLoader workers share the
    tensors without copying. :meth:`query_videos` and :meth:`query_columns` have the signatures of
    LeRobot's ``DatasetReader._query_videos`` and ``_query_hf_dataset``, whose places they take
    (:func:`keep_data_in_memory`).
    """

    def __init__(self, dataset: "TrainingDataset") -> None:
        meta, reader = dataset.meta, dataset._ensure_reader()
        if reader.hf_dataset is None:
            reader.load_and_activate()
        self.video_keys = set(meta.video_keys)
        self.tolerance_s, self.uint8 = reader._tolerance_s, reader._return_uint8
        self.absolute_to_relative = reader._absolute_to_relative_idx
        chunked = [key for key in (reader.delta_indices or {}) if key not in self.video_keys]
        columns = dataset.hf_dataset.select_columns(["timestamp", "episode_index", *chunked]).with_format("torch")[:]
        self.columns = {key: columns[key] for key in chunked}
        timestamps, episode_of = columns["timestamp"].reshape(-1), columns["episode_index"].reshape(-1)
        self.timestamps: dict[int, torch.Tensor] = {}
        self.frames: dict[tuple[str, int], torch.Tensor] = {}
        for episode in episode_of.unique().tolist():
            times = timestamps[episode_of == episode].sort().values
            self.timestamps[episode] = times
            for key in meta.video_keys:
                start = meta.episodes[episode][f"videos/{key}/from_timestamp"]
                self.frames[key, episode] = video_utils.decode_video_frames(
                    dataset.root / meta.get_video_file_path(episode, key),
                    [start + t for t in times.tolist()],
                    self.tolerance_s,
                    reader._video_backend,
                    return_uint8=True,
                )
        video_utils._default_decoder_cache.clear()  # forked workers must not inherit used decoders
        held = [*self.frames.values(), *self.columns.values()]
        self.nbytes = sum(tensor.numel() * tensor.element_size() for tensor in held)

    @staticmethod
    def bytes_needed(dataset: "TrainingDataset") -> int:
        """About what ``dataset`` takes in memory (its frames; the columns are small), from its metadata alone."""
        meta = dataset.meta
        return len(dataset) * sum(math.prod(meta.features[key]["shape"]) for key in meta.video_keys)

    def query_videos(self, query_timestamps: dict[str, list[float]], ep_idx: int) -> dict[str, torch.Tensor]:
        """The frames of episode ``ep_idx`` at each camera's timestamps (seconds from the episode's start)."""
        times = self.timestamps[ep_idx]
        result = {}
        for key, query in query_timestamps.items():
            distance, index = (torch.tensor(query)[:, None] - times[None, :]).abs().min(1)
            if (distance >= self.tolerance_s).any():
                raise ValueError(f"episode {ep_idx} has no {key} frame within {self.tolerance_s} s of {query}")
            frames = self.frames[key, ep_idx][index]
            result[key] = (frames if self.uint8 else (frames / 255.0).type(torch.float32)).squeeze(0)
        return result

    def query_columns(self, query_indices: dict[str, list[int]]) -> dict[str, torch.Tensor]:
        """The chunked columns' rows at dataset indices (absolute, as LeRobot's query gives them)."""
        result = {}
        for key, indices in query_indices.items():
            if key in self.video_keys:
                continue
            if self.absolute_to_relative is not None:
                indices = [self.absolute_to_relative[index] for index in indices]
            result[key] = self.columns[key][indices]
        return result


def available_memory_bytes() -> int | None:
    """Memory the system can give without swapping (Linux's MemAvailable; None where it is not known)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def keep_data_in_memory(dataset: Dataset, max_share_of_memory: float = 0.8) -> int:
    """Hold every ``TrainingDataset`` behind ``dataset`` in memory (see :class:`DataInMemory`) and read
    its items from there; returns the bytes held. Raises ValueError, before decoding anything, where
    the data would take more than ``max_share_of_memory`` of the memory available."""
    held = [part for part in dataset_parts(dataset) if isinstance(part, TrainingDataset)]  # others read as they do
    parts = [part for part in held if part.in_memory is None]
    needed = sum(DataInMemory.bytes_needed(part) for part in parts)
    available = available_memory_bytes()
    if available is not None and needed > max_share_of_memory * available:
        raise ValueError(
            f"the training data's decoded frames would take {needed / 2**30:.1f} GiB, more than "
            f"{max_share_of_memory:.0%} of the {available / 2**30:.1f} GiB of memory available"
        )
    for part in parts:
        part.in_memory = DataInMemory(part)
        reader = part._ensure_reader()
        reader._query_videos, reader._query_hf_dataset = part.in_memory.query_videos, part.in_memory.query_columns
    return sum(part.in_memory.nbytes for part in held)


def concat_datasets(datasets: Sequence["TrainingDataset"]) -> Dataset:
    """One dataset of ``datasets`` to train on: the only one itself, several as a ``ConcatDataset``."""
    return datasets[0] if len(datasets) == 1 else ConcatDataset(datasets)


def dataset_parts(dataset: Dataset) -> list["TrainingDataset"]:
    """The ``TrainingDataset`` s behind ``dataset`` (itself, the parts of a ``ConcatDataset``, what a ``Subset`` reads)."""
    if isinstance(dataset, ConcatDataset):
        return [part for inner in dataset.datasets for part in dataset_parts(inner)]
    if isinstance(dataset, Subset):
        return dataset_parts(dataset.dataset)
    return [dataset]


def hold_out_episodes(dataset: Dataset, episodes: int, seed: int = 0) -> tuple[Dataset, Subset | None]:
    """Split ``dataset`` (a ``TrainingDataset`` or a ``ConcatDataset`` of them) into training and
    validation frames by whole episodes: ``episodes`` of them, drawn with ``seed``, go to validation,
    so no validation frame shares an episode with a training frame. ``episodes=0``: (dataset, None).
    """
    if episodes == 0:
        return dataset, None
    parts = dataset.datasets if isinstance(dataset, ConcatDataset) else [dataset]
    ranges, offset = [], 0
    for part in parts:
        meta, part_start = part.meta.episodes, offset
        for episode in range(len(meta)) if part.episodes is None else sorted(part.episodes):  # items follow episode order
            length = meta["dataset_to_index"][episode] - meta["dataset_from_index"][episode]
            ranges.append((offset, offset + length))
            offset += length
        if offset - part_start != len(part):
            raise ValueError(f"dataset at {part.root}: its episodes' lengths do not add up to its {len(part)} frames")
    if not 0 < episodes < len(ranges):
        raise ValueError(
            f"cannot hold out {episodes} of the dataset's {len(ranges)} episodes for validation: keep some to train on"
        )
    held_out = set(torch.randperm(len(ranges), generator=torch.Generator().manual_seed(seed))[:episodes].tolist())
    frames = {True: [], False: []}
    for index, (a, b) in enumerate(ranges):
        frames[index in held_out].extend(range(a, b))
    return Subset(dataset, frames[False]), Subset(dataset, frames[True])


def executed_prefix(executed: torch.Tensor) -> torch.Tensor:
    """Chunk steps (C,) whose earlier steps were all executed as recorded: the target's consistent prefix."""
    return torch.cat([executed.new_ones(1), executed[:-1].long().cumprod(0).bool()])


def make_dataloader(
    dataset: LeRobotDataset, batch_size: int, num_workers: int = 0, shuffle: bool = True, **loader_kwargs: Any
) -> DataLoader:
    """A DataLoader whose workers are forked and open their own video decoders.

    Importing TorchRL makes "spawn" the global start method, and spawned workers re-import torch
    (seconds each on 2 cores) and re-run an unguarded main script, so workers are forked unless
    ``multiprocessing_context`` says otherwise. Forked workers inherit LeRobot's process-wide
    torchcodec decoder cache, and a decoder the parent already used can crash there ("Could not
    push packet to decoder"), so each worker empties its copy first, then runs ``worker_init_fn``.
    """
    if num_workers > 0:
        loader_kwargs.setdefault("multiprocessing_context", "fork")
        loader_kwargs["worker_init_fn"] = partial(_init_worker, loader_kwargs.get("worker_init_fn"))
    return DataLoader(dataset, batch_size=batch_size, num_workers=num_workers, shuffle=shuffle, **loader_kwargs)


def batch_to_tensordict(batch: dict[str, Any]) -> TensorDict:
    """A collated LeRobot batch in the canonical VLA layout the policy reads.

    Cameras (float [B, 3, H, W] in [0, 1]), state, health and the action chunk [B, C, 7] go to
    their step keys (so do joint positions and velocities where the dataset has them), the task
    strings to ``language_instruction``, ``action_is_pad`` stays.
    """
    missing = [name for name in (*POLICY_FEATURES, "task", ACTION_IS_PAD_KEY) if name not in batch]
    if missing:
        raise ValueError(f"batch lacks {missing}; open the dataset with open_training_dataset")
    size = len(batch["task"])
    out = TensorDict({key: batch[name] for name, key in STEP_KEYS.items() if name in batch}, batch_size=[size])
    out[ACTION_IS_PAD_KEY] = batch[ACTION_IS_PAD_KEY].to(torch.bool)
    out[INSTRUCTION_KEY] = NonTensorStack(*batch["task"])
    return out


def read_episode_metadata(root: str | Path) -> pd.DataFrame:
    """One row per episode (index ``episode_index``): task, length and the ``meta.*`` values.

    ``init_health`` holds float32 arrays; ``source`` is the lower-case name of its ``Source`` code.
    """
    names = ["episode_index", "frame_index", "task_index", *_EPISODE_COLUMNS]
    frames = read_frame_table(root, names).to_pandas()
    episodes = frames[frames["frame_index"] == 0].set_index("episode_index").sort_index()
    tasks = load_tasks(Path(root))
    task_names = pd.Series(tasks.index, index=tasks["task_index"])
    table = episodes[list(_EPISODE_COLUMNS)].rename(columns=_EPISODE_COLUMNS)
    table.insert(0, "task", task_names[episodes["task_index"]].to_numpy())
    table.insert(1, "length", frames.groupby("episode_index").size())
    table["source"] = [Source(code).name.lower() for code in table["source"]]
    return table


def read_frame_table(root: str | Path, columns: list[str]) -> pa.Table:
    """Some columns of every frame, read straight from the data parquet files."""
    return pa_ds.dataset(_dataset_root(root) / "data", format="parquet").to_table(columns=columns)


def _dataset_root(root: str | Path) -> Path:
    """``root`` once it holds a complete local dataset: what a killed recording left after its last
    commit is rolled back first (``hvla.data.commits``); otherwise an error naming the root and
    what to do, never LeRobot's hub fallback."""
    root = Path(root)
    recover(root)
    check_finalized(root)
    return root


def _init_worker(user_init: Callable[[int], None] | None, worker_id: int) -> None:
    video_utils._default_decoder_cache.clear()
    if user_init is not None:
        user_init(worker_id)
