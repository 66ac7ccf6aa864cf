"""External LeRobot datasets: a dataset in the schema of LeRobot's LIBERO datasets, written here, trains
through the LIBERO feature map; a dataset without health reads as healthy; bad maps and sizes fail first."""

import re
import warnings
from pathlib import Path

import draccus
import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from test_training import IMAGE, TINY

from hvla.data import FeatureMap, batch_to_tensordict, dataset_quantile_stats, make_dataloader, open_training_dataset
from hvla.keys import ACTION_IS_PAD_KEY, CHUNK_SIZE, HEALTH_KEY, STATE_KEY, image_key
from hvla.modules import HealthConditionedVLA, HealthVLAConfig
from hvla.trainers import MethodConfig, TrainConfig, fine_tune, train
from hvla.trainers.dagger import describe_action_range

PRESET = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "features" / "libero.yaml"
STORED = 48  # LIBERO stores 256 x 256; the tiny model (test_training's) reads IMAGE x IMAGE
FRAMES = 12
STEPS = dict(steps=3, batch_size=4, warmup_steps=1, num_workers=0, log_every=1, checkpoint_every=3)
NO_HEALTH = "has no observation.health"


def _libero_features() -> dict[str, dict]:
    """The features of LeRobot's LIBERO datasets (cameras as PNG images here instead of videos, and smaller)."""
    camera = {"dtype": "image", "shape": (STORED, STORED, 3), "names": ["height", "width", "rgb"]}
    return {
        "observation.images.image": camera,
        "observation.images.wrist_image": dict(camera),
        "observation.state": {
            "dtype": "float32",
            "shape": (8,),
            "names": {"motors": ["x", "y", "z", "axis_angle1", "axis_angle2", "axis_angle3", "gripper", "gripper"]},
        },
        "action": {
            "dtype": "float32",
            "shape": (7,),
            "names": {"motors": ["x", "y", "z", "axis_angle1", "axis_angle2", "axis_angle3", "gripper"]},
        },
    }


@pytest.fixture(scope="module")
def libero_root(tmp_path_factory) -> Path:
    """Two episodes; the gripper opens (-1) for the first half of each and closes (+1) after."""
    root = tmp_path_factory.mktemp("external") / "libero_spatial"
    dataset = LeRobotDataset.create("someone/libero_spatial", fps=20, features=_libero_features(), root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for task in ("pick up the black bowl next to the plate", "pick up the black bowl on the stove"):
        for step in range(FRAMES):
            action = rng.uniform(-0.5, 0.5, 7).astype(np.float32)
            action[6] = -1.0 if step < FRAMES // 2 else 1.0
            dataset.add_frame(
                {
                    "observation.images.image": rng.integers(0, 256, (STORED, STORED, 3), dtype=np.uint8),
                    "observation.images.wrist_image": rng.integers(0, 256, (STORED, STORED, 3), dtype=np.uint8),
                    "observation.state": rng.normal(size=8).astype(np.float32),
                    "action": action,
                    "task": task,
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


def _libero_map(**overrides) -> FeatureMap:
    """The shipped preset as the recipes parse it (``--data.features "include ..."``), with field overrides."""
    preset = draccus.parse(FeatureMap, args=["--config_path", str(PRESET)])
    return FeatureMap(**{**preset.__dict__, **overrides})


def _health_warnings(caught: list[warnings.WarningMessage]) -> list[str]:
    return [str(w.message) for w in caught if NO_HEALTH in str(w.message)]


def test_libero_preset_file_is_feature_map_libero():
    assert _libero_map() == FeatureMap.libero()


def test_libero_dataset_reads_as_hvla_features_healthy_and_says_so_once(libero_root):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dataset = open_training_dataset(libero_root, features=_libero_map(image_size=IMAGE))
        item = dataset[FRAMES - 3]  # the first episode's last frames: the chunk runs past its end
        batch = batch_to_tensordict(next(iter(make_dataloader(dataset, batch_size=5, shuffle=False))))
    assert _health_warnings(caught) == [f"dataset at {libero_root} {NO_HEALTH}: every frame reads as healthy (ones)"]

    for camera in ("agentview", "wrist"):
        assert batch[image_key(camera)].shape == (5, 3, IMAGE, IMAGE)
        assert batch[image_key(camera)].min() >= 0 and batch[image_key(camera)].max() <= 1
    assert batch[STATE_KEY].shape == (5, 8)
    assert torch.equal(batch[HEALTH_KEY], torch.ones(5, 7))
    assert batch["action"].shape == (5, CHUNK_SIZE, 7) and batch[ACTION_IS_PAD_KEY].shape == (5, CHUNK_SIZE)
    assert "observation.images.image" not in item and "observation.images.agentview" in item

    # LIBERO's gripper is hvla's (-1 open, +1 close): the chunk keeps the stored values, padded past the episode end.
    raw = torch.as_tensor(np.stack(dataset.hf_dataset["action"][FRAMES - 3 : FRAMES]))
    assert torch.equal(item["action"][:3], raw)
    assert item["action"][:, 6].tolist() == [1.0] * CHUNK_SIZE
    assert item[ACTION_IS_PAD_KEY].tolist() == [False] * 3 + [True] * (CHUNK_SIZE - 3)
    assert torch.equal(dataset.column("action"), torch.as_tensor(np.stack(dataset.hf_dataset["action"])))
    assert torch.equal(dataset.column("observation.health"), torch.ones(2 * FRAMES, 7))


def test_another_gripper_convention_is_mapped_to_hvla(libero_root):
    """A dataset storing 1 = open, 0 = close (upstream VLA-Adapter's training convention) reads as -1 / +1."""
    flipped = FeatureMap(gripper_open=1.0, gripper_close=0.0)
    assert flipped.gripper_to_hvla(torch.tensor([[0.5] * 6 + [1.0], [0.5] * 6 + [0.0]])).tolist() == [
        [0.5] * 6 + [-1.0],
        [0.5] * 6 + [1.0],
    ]
    with pytest.warns(UserWarning, match=NO_HEALTH):
        dataset = open_training_dataset(libero_root, features=_libero_map(image_size=IMAGE, gripper_open=1.0, gripper_close=-1.0))
    assert dataset[0]["action"][0, 6] == 1.0  # stored -1 (open, LIBERO) read as +1 under a flipped convention
    assert torch.equal(dataset.column("action")[:, 6], -torch.as_tensor(np.stack(dataset.hf_dataset["action"]))[:, 6])


def test_a_map_missing_a_source_fails_naming_it_and_listing_the_dataset(libero_root):
    with pytest.raises(
        ValueError, match=r"no observation\.images\.agentview, observation\.images\.wrist;.*'observation\.images\.image'"
    ):
        open_training_dataset(libero_root)  # hvla's own names
    renamed = {
        "observation.images.image": "observation.images.agentview",
        "observation.images.eye_in_hand": "observation.images.wrist",
    }
    with pytest.raises(
        ValueError, match=r"no observation\.images\.eye_in_hand \(read as observation\.images\.wrist\); it has \["
    ):
        open_training_dataset(libero_root, features=FeatureMap(rename_map=renamed))
    with pytest.raises(ValueError, match=r"no observation\.joint_health \(read as observation\.health\)"):
        open_training_dataset(
            libero_root,
            features=_libero_map(rename_map={**FeatureMap.libero().rename_map, "observation.joint_health": "observation.health"}),
        )
    with pytest.raises(ValueError, match="maps onto \\['observation.images.front'\\], which the policy does not read"):
        FeatureMap(rename_map={"observation.images.image": "observation.images.front"})


def test_sizes_the_model_does_not_read_fail_before_training(libero_root, tmp_path):
    policy = HealthConditionedVLA(TINY)
    with pytest.warns(UserWarning, match=NO_HEALTH):
        stored_size = open_training_dataset(libero_root, features=_libero_map())
    with pytest.raises(
        ValueError,
        match=rf"observation\.images\.image is \(3, {STORED}, {STORED}\), the model reads \(3, {IMAGE}, {IMAGE}\).*"
        rf"--data.features.image_size {IMAGE}",
    ):
        train(policy, stored_size, TrainConfig(**STEPS), tmp_path / "run")
    wider_state = HealthConditionedVLA(HealthVLAConfig(**{**TINY.__dict__, "state_dim": 9}))
    with pytest.warns(UserWarning, match=NO_HEALTH):
        resized = open_training_dataset(libero_root, features=_libero_map(image_size=IMAGE))
    with pytest.raises(ValueError, match=r"observation\.state is \(8,\), the model reads \(9,\)$"):
        train(wider_state, resized, TrainConfig(**STEPS), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_bc_recipes_train_on_the_libero_dataset(libero_root, tmp_path):
    """pretrain's path (a fresh model normalised by the dataset's statistics, all parameters), then
    bc_finetune's (a health-conditioned copy of that base, the paper's groups), on the LIBERO data."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dataset = open_training_dataset(libero_root, features=_libero_map(image_size=IMAGE))
        torch.manual_seed(0)
        base = HealthConditionedVLA(TINY)
        stats = dataset_quantile_stats(dataset)
        base.set_normalization_stats(stats)
        pretrained = train(base, dataset, TrainConfig(**STEPS), tmp_path / "pretrain")
        action_range = describe_action_range(HealthConditionedVLA.from_pretrained(pretrained.model_dir), dataset, "libero")
        paper = MethodConfig(trainable=("health_projector", "action_queries"), health_residual=False, healthy_anchored=False)
        finetuned = fine_tune(pretrained.model_dir, [dataset], paper, TrainConfig(**STEPS), tmp_path / "finetune")
    assert len(_health_warnings(caught)) == 1
    assert re.search(r"\(-1: healthy\): -1: \d+%$", action_range)  # every frame counts as healthy
    actions = dataset.column("action")
    assert torch.allclose(stats["action"]["q01"], torch.quantile(actions, 0.01, dim=0))
    assert torch.equal(stats["observation.health"]["q01"], torch.ones(7))
    assert pretrained.steps == finetuned.steps == 3 and np.isfinite([pretrained.final_loss, finetuned.final_loss]).all()
    model = HealthConditionedVLA.from_pretrained(finetuned.model_dir)
    assert model.config.use_health and torch.equal(model.normalization_stats()["action"]["q99"], stats["action"]["q99"])
