"""The recipes' configurations and the library pieces they wire: what runs when no flag is given."""

import dataclasses
import importlib.util
import runpy
from pathlib import Path
from types import SimpleNamespace

import pandas as pd
import pytest

from hvla.configs import parse_config
from hvla.configs.bc_finetune import SHIPPED_BASE, BCFinetuneConfig
from hvla.configs.pretrain import PretrainConfig
from hvla.configs.rl_refine import RLRefineConfig
from hvla.data.caching import (
    base_evaluation_dir,
    checkpoint_id,
    expert_labelled_data_root,
    finetune_data_root,
    healthy_data_root,
)
from hvla.envs import EnvBackend
from hvla.envs import arm_env as arm_env_module
from hvla.evaluation.stats import DEGRADED_POOL, differences_beyond_noise
from hvla.modules import PAPER_TRAINABLE_GROUPS, HealthConditionedVLA
from hvla.trainers import RefineConfig, TrainConfig, export_model
from hvla.trainers.dagger import DaggerConfig, MethodConfig
from hvla.trainers.residual import ResidualPPOConfig

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
PRESETS = RECIPES / "configs"
HAS_LIBERO = importlib.util.find_spec("libero") is not None
dagger_module = importlib.import_module("hvla.trainers.dagger")


def test_bc_finetune_default_method_is_the_residual_with_two_dagger_rounds():
    config = parse_config(BCFinetuneConfig, [])
    assert config.method.trainable == ("health_projector", "health_residual")
    assert (config.method.health_residual, config.method.healthy_anchored, config.train.clip_action_targets) == (True, True, False)
    assert config.dagger.rounds == 2 and config.dagger.expert_share == 0.5
    assert (config.train.steps, config.train.lr, config.train.warmup_steps) == (600, 1e-3, 50)
    assert config.base == SHIPPED_BASE and config.eval.first_init_state == 30
    assert (config.data.episodes_per_cell, config.data.healthy_per_task) == (1, 5)


def test_bc_finetune_residual_dagger_preset_is_the_default():
    assert parse_config(BCFinetuneConfig, ["--config_path", str(PRESETS / "bc_finetune/residual_dagger.yaml")]) == BCFinetuneConfig()


def test_bc_finetune_paper_preset_trains_the_projector_and_action_queries_on_expert_data():
    config = parse_config(BCFinetuneConfig, ["--config_path", str(PRESETS / "bc_finetune/paper.yaml")])
    assert config.method.trainable == tuple(PAPER_TRAINABLE_GROUPS) == ("health_projector", "action_queries")
    assert (config.method.health_residual, config.method.healthy_anchored, config.train.clip_action_targets) == (False, False, True)
    assert config.dagger.rounds == 0 and config.train.steps == 600


def test_bc_finetune_broad_health_preset_adds_random_episodes_over_healths_whole_range():
    config = parse_config(BCFinetuneConfig, ["--config_path", str(PRESETS / "bc_finetune/broad_health.yaml")])
    assert (config.data.random_episodes, config.train.steps, config.dagger.rounds) == (1500, 2000, 0)
    assert config.method == BCFinetuneConfig().method
    random = config.data.random_specs()
    degraded = [sum(h < 1 for h in spec.health) for spec in random]
    assert set(degraded) == {0, 1, 2, 3} and degraded.count(1) > degraded.count(2) > degraded.count(3)
    assert any(spec.onset_step is not None for spec in random)
    assert len({round(min(spec.health), 3) for spec in random}) > 100  # continuous, not the paper's four levels
    assert len(config.data.plan()) == len(BCFinetuneConfig().data.plan()) + 1500


def test_bc_finetune_healthy_replay_is_the_bases_healthy_plan_from_the_training_split():
    assert BCFinetuneConfig().data.replay_plan() == []
    replay = parse_config(BCFinetuneConfig, ["--data.healthy_replay_per_task", "30"]).data.replay_plan()
    assert len(replay) == 300 and all(min(spec.health) == 1.0 and spec.onset_step is None for spec in replay)
    assert {spec.init_state_id for spec in replay} == set(range(30))
    with pytest.raises(SystemExit, match="healthy_replay_per_task"):
        parse_config(BCFinetuneConfig, ["--data.healthy_replay_per_task", "31"])  # init state 30 is an evaluation one
    with pytest.raises(SystemExit, match="healthy_replay_per_task must be >= 0"):
        parse_config(BCFinetuneConfig, ["--data.healthy_replay_per_task", "-1"])


def test_bc_finetune_extra_datasets_must_exist_before_anything_records(tmp_path: Path):
    dataset = tmp_path / "broad_seed2"
    (dataset / "meta").mkdir(parents=True)
    (dataset / "meta" / "info.json").write_text("{}")
    assert parse_config(BCFinetuneConfig, ["--data.extra_paths", f"[{dataset}]"]).data.extra_paths == (dataset,)
    with pytest.raises(SystemExit, match=f"--data.extra_paths: no LeRobot dataset at {tmp_path / 'missing'}"):
        parse_config(BCFinetuneConfig, ["--data.extra_paths", f"[{dataset}, {tmp_path / 'missing'}]"])


def test_pretrain_trains_on_its_extra_datasets_beside_the_first(tmp_path: Path, monkeypatch):
    roots = [tmp_path / name for name in ("clean", "dart_0.15")]
    for root in roots:
        (root / "meta").mkdir(parents=True)
        (root / "meta" / "info.json").write_text("{}")
    frames = {roots[0]: 5, roots[1]: 3}
    trained = []

    def train(policy, dataset, *args, **kwargs):
        trained.append(dataset)
        raise _Recorded

    main = runpy.run_path(str(RECIPES / "pretrain.py"))["main"]
    successful_only = []

    def open_training_dataset(path, features, **kwargs):
        successful_only.append(kwargs["successful_only"])
        return [path] * frames[path]

    monkeypatch.setitem(main.__globals__, "open_training_dataset", open_training_dataset)
    monkeypatch.setitem(main.__globals__, "train", train)
    config = parse_config(PretrainConfig, ["--data.path", str(roots[0]), "--data.extra_paths", f"[{roots[1]}]",
                                           "--init", str(SHIPPED_BASE), "--output", str(tmp_path / "run")])
    with pytest.raises(_Recorded):
        main(config)
    assert len(trained[0]) == 8 and trained[0][7] == roots[1]
    assert successful_only == [True, True]  # failed demonstrations are dropped from every dataset by default
    with pytest.raises(SystemExit, match=f"--data.extra_paths: no LeRobot dataset at {tmp_path / 'missing'}"):
        parse_config(PretrainConfig, ["--data.extra_paths", f"[{tmp_path / 'missing'}]"])


def test_flags_override_a_preset_field_by_field():
    config = parse_config(BCFinetuneConfig, [
        "--config_path", str(PRESETS / "bc_finetune/paper.yaml"), "--method.healthy_anchored", "true",
        "--method.trainable", "[health_projector]", "--dagger.rounds", "1", "--train.steps", "1000",
    ])
    assert (config.method.trainable, config.method.healthy_anchored, config.method.health_residual) == (("health_projector",), True, False)
    assert (config.dagger.rounds, config.train.steps, config.train.lr, config.train.warmup_steps) == (1, 1000, 1e-3, 50)


def test_bc_finetune_refuses_training_a_residual_it_does_not_have():
    with pytest.raises(SystemExit, match="--method.trainable health_residual needs the residual"):
        parse_config(BCFinetuneConfig, ["--method.health_residual", "false"])


def test_train_presets_are_the_paper_and_cpu_settings():
    paper = parse_config(BCFinetuneConfig, ["--config_path", str(PRESETS / "bc_finetune/paper.yaml"),
                                            "--train", f"include {PRESETS / 'train/paper.yaml'}"])
    assert dataclasses.asdict(paper.train) == dataclasses.asdict(TrainConfig.paper())
    finetune = parse_config(BCFinetuneConfig, ["--train", f"include {PRESETS / 'train/cpu_finetune.yaml'}"])
    assert finetune.train == BCFinetuneConfig().train
    pretrain = parse_config(PretrainConfig, ["--train", f"include {PRESETS / 'train/cpu_pretrain.yaml'}"])
    assert pretrain.train == PretrainConfig().train and pretrain.train.steps == 3000


def test_rl_refine_starts_from_the_best_shipped_health_conditioned_model():
    config = parse_config(RLRefineConfig, [])
    assert config.checkpoint.parent == SHIPPED_BASE.parent and config.checkpoint.name == "health_broad_head"
    model = HealthConditionedVLA.from_pretrained(config.checkpoint)
    assert model.config.use_health and model.config.health_residual


def test_rl_refine_tiny_preset_is_refine_config_tiny(tmp_path):
    checkpoint = tmp_path / "bc"
    checkpoint.mkdir()
    (checkpoint / "config.json").write_text('{"config": {"use_health": true}}')
    config = parse_config(RLRefineConfig, ["--checkpoint", str(checkpoint), "--config_path", str(PRESETS / "rl_refine/tiny.yaml")])
    assert config.refine == RefineConfig.tiny() and config.residual == ResidualPPOConfig.tiny()


def test_cache_names_follow_the_plan_and_the_checkpoint(tmp_path):
    assert finetune_data_root(1, 5).name.startswith("finetune_expert")
    assert finetune_data_root(2, 5) != finetune_data_root(1, 5) != finetune_data_root(1, 5, execution_noise=0.3)
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text((SHIPPED_BASE / "config.json").read_text().replace("model-", "model-0"))
    assert checkpoint_id(SHIPPED_BASE) == checkpoint_id(SHIPPED_BASE) != checkpoint_id(other)
    assert checkpoint_id(SHIPPED_BASE) in finetune_data_root(1, 5, policy_first=SHIPPED_BASE).name
    assert base_evaluation_dir(SHIPPED_BASE, None) != base_evaluation_dir(SHIPPED_BASE, 4)
    data = finetune_data_root(1, 5)
    assert expert_labelled_data_root(data, SHIPPED_BASE, 0.5) != expert_labelled_data_root(data, other, 0.5)
    assert expert_labelled_data_root(data, SHIPPED_BASE, 0.5) != expert_labelled_data_root(data, SHIPPED_BASE, 0.5, policy_first=True)


def test_cache_names_follow_the_backend():
    libero = EnvBackend("libero") if HAS_LIBERO else None
    assert healthy_data_root(30, 0, 0.0).name.startswith("healthy_30_expert")  # our suite's caches keep their names
    assert finetune_data_root(1, 5).name.startswith("finetune_expert")
    assert base_evaluation_dir(SHIPPED_BASE, None).name.startswith("base_")
    if libero is None:
        return
    fast = EnvBackend("libero", fast_render=True)
    assert healthy_data_root(30, 0, 0.0, libero).name == "libero_" + healthy_data_root(30, 0, 0.0).name
    assert healthy_data_root(30, 0, 0.0, fast).name == "libero_fast_" + healthy_data_root(30, 0, 0.0).name
    assert finetune_data_root(1, 5, backend=libero).name == "libero_" + finetune_data_root(1, 5).name
    assert base_evaluation_dir(SHIPPED_BASE, None, libero).name == "libero_" + base_evaluation_dir(SHIPPED_BASE, None).name


def test_the_libero_backend_without_libero_is_refused_when_configured(monkeypatch):
    monkeypatch.setattr(arm_env_module.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(SystemExit, match="needs LIBERO"):
        parse_config(PretrainConfig, ["--env.name", "libero"])


class _Recorded(Exception):
    """Raised by a stand-in for ``ensure_dataset``: the test stops where the recording would start."""


@pytest.mark.skipif(not HAS_LIBERO, reason="the LIBERO backend needs the libero extra")
def test_pretrain_bc_finetune_and_dagger_record_on_the_configured_backend(tmp_path, monkeypatch):
    recordings = []

    def record(root, plan, episodes, workers):
        recordings.append((root, episodes))
        raise _Recorded

    flags = ["--env.name", "libero", "--output", str(tmp_path)]
    for recipe, config in (("pretrain.py", parse_config(PretrainConfig, flags)),
                           ("bc_finetune.py", parse_config(BCFinetuneConfig, flags))):
        main = runpy.run_path(str(RECIPES / recipe))["main"]
        monkeypatch.setitem(main.__globals__, "ensure_dataset", record)
        with pytest.raises(_Recorded):
            main(config)
    monkeypatch.setattr(dagger_module, "ensure_dataset", record)
    with pytest.raises(_Recorded):
        dagger_module.dagger(SHIPPED_BASE, SimpleNamespace(root=tmp_path / "libero_data"), [],
                             SimpleNamespace(model_dir=SHIPPED_BASE), MethodConfig(), DaggerConfig(rounds=1),
                             TrainConfig(), tmp_path, backend=EnvBackend("libero"))
    assert [root.name.split("_")[0] for root, _ in recordings] == ["libero"] * 3
    assert [episodes.backend for _, episodes in recordings] == [EnvBackend("libero")] * 3


def test_bc_finetune_random_episodes_join_the_plan_dagger_replays_and_name_the_cache():
    flags = ["--data.random_episodes", "12", "--data.health.num_degraded", "[2, 3]", "--data.health.onset_probability", "0.5"]
    data = parse_config(BCFinetuneConfig, flags).data
    default = parse_config(BCFinetuneConfig, []).data
    extra = data.random_specs()
    assert default.random_specs() == [] and data.clean_plan() == default.clean_plan() + extra and len(extra) == 12
    assert all(2 <= sum(h < 1 for h in spec.health) <= 3 for spec in extra)
    assert any(spec.onset_step is not None for spec in extra)
    assert all(spec.init_state_id < 30 for spec in extra)
    assert finetune_data_root(1, 5, random_specs=extra) != finetune_data_root(1, 5)
    with pytest.raises(SystemExit, match="random_episodes"):
        parse_config(BCFinetuneConfig, ["--data.random_episodes", "-1"])


def test_differences_beyond_noise_lists_the_significant_cells_and_the_pool():
    paired = pd.DataFrame([
        {"condition": "J1-w0.9", "pairs": 10, "model_successes": 9, "baseline_successes": 1, "p_value": 0.004},
        {"condition": "J3-w0.9", "pairs": 10, "model_successes": 1, "baseline_successes": 9, "p_value": 0.004},
        {"condition": "J5-w0.9", "pairs": 10, "model_successes": 6, "baseline_successes": 5, "p_value": 1.0},
        {"condition": DEGRADED_POOL, "pairs": 30, "model_successes": 16, "baseline_successes": 15, "p_value": 1.0},
    ])
    better, worse, pooled = differences_beyond_noise(paired).splitlines()
    assert "J1-w0.9 (1 -> 9 of 10" in better and "J3" not in better and "J5" not in better
    assert "J3-w0.9 (9 -> 1 of 10" in worse and "J1" not in worse
    assert pooled.startswith(f"pooled: {DEGRADED_POOL} (15 -> 16 of 30")


def test_export_replaces_an_earlier_export_entirely(tmp_path):
    destination = tmp_path / "checkpoints" / "base"
    destination.mkdir(parents=True)
    (destination / "model-old.safetensors").write_bytes(b"old")
    (destination / "config.json").write_text("old")
    model = tmp_path / "run" / "model"
    model.mkdir(parents=True)
    (model / "model-new.safetensors").write_bytes(b"new")
    (model / "config.json").write_text("new")
    export_model(model, destination)
    assert sorted(p.name for p in destination.iterdir()) == ["config.json", "model-new.safetensors"]
    assert (destination / "config.json").read_text() == "new"
    assert sorted(p.name for p in destination.parent.iterdir()) == ["base"]
