"""The recipes' configurations: every bad flag is refused at parse time, with a message naming it."""

import json
from pathlib import Path

import pytest

from hvla.configs import parse_config
from hvla.configs.bc_finetune import BCFinetuneConfig
from hvla.configs.collect import CollectConfig
from hvla.configs.evaluate import EvaluateConfig
from hvla.configs.pretrain import PretrainConfig
from hvla.configs.rl_refine import RLRefineConfig
from hvla.envs.tasks import EVAL_INIT_STATES, TRAIN_INIT_STATES
from hvla.trainers import RefineConfig


@pytest.fixture
def health_checkpoint(tmp_path: Path) -> Path:
    """A directory that passes as a health-conditioned checkpoint (only its config.json is read at parse time)."""
    return _fake_checkpoint(tmp_path / "bc", use_health=True)


def _fake_checkpoint(directory: Path, use_health: bool) -> Path:
    directory.mkdir(parents=True)
    (directory / "config.json").write_text(json.dumps({"config": {"use_health": use_health}}))
    return directory


FLAG_MATRIX = [
    (BCFinetuneConfig, ["--eval.joints", "[9]"], "--eval.joints"),
    (BCFinetuneConfig, ["--eval.workers", "0"], "--eval.workers"),
    (BCFinetuneConfig, ["--eval.episodes_per_cell", "-1"], "--eval.episodes_per_cell"),
    (BCFinetuneConfig, ["--eval.execute_steps", "0"], "--eval.execute_steps"),
    (BCFinetuneConfig, ["--eval.episodes_per_cell", "21"], "--eval.first_init_state with --eval.episodes_per_cell"),
    (BCFinetuneConfig, ["--eval.first_init_state", "20"], "--eval.first_init_state with --eval.episodes_per_cell"),
    (BCFinetuneConfig, ["--data.healthy_per_task", "11"], "--data.healthy_per_task"),
    (BCFinetuneConfig, ["--data.episodes_per_cell", "31"], "--data.episodes_per_cell"),
    (BCFinetuneConfig, ["--train.steps", "0"], "--train.steps"),
    (BCFinetuneConfig, ["--train.ema_decay", "1"], "--train.ema_decay must lie in \\(0, 1\\)"),
    (BCFinetuneConfig, ["--dagger.expert_share", "1.5"], "--dagger.expert_share"),
    (BCFinetuneConfig, ["--dagger.rounds", "0", "--dagger.policy_first", "true"], "--dagger.policy_first"),
    (BCFinetuneConfig, ["--data.policy_first", "true", "--data.execution_noise", "0.3"], "--data.execution_noise"),
    (CollectConfig, ["--episodes", "-5"], "--episodes must be >= 1"),
    (CollectConfig, ["--health.num_degraded", "9"], "num_degraded must lie in 1..7"),
    (CollectConfig, ["--health.onset_probability", "2"], "onset_probability must lie in \\[0, 1\\]"),
    (CollectConfig, ["--plan", "grid", "--episodes_per_cell", "31"], "--episodes_per_cell"),
    (CollectConfig, ["--plan", "healthy", "--episodes_per_task", "31"], "--episodes_per_task"),
    (CollectConfig, ["--recording.image_size", "[128, 64]"], "--recording.image_size"),
    (CollectConfig, ["--env.name", "gazebo"], "--env.name"),
    (PretrainConfig, ["--train.steps", "-1"], "--train.steps must be >= 1"),
    (PretrainConfig, ["--train.batch_size", "0"], "--train.batch_size must be >= 1"),
    (PretrainConfig, ["--data.episodes_per_task", "31"], "--data.episodes_per_task"),
    (PretrainConfig, ["--eval.first_init_state", "0"], "--eval.first_init_state"),
    (PretrainConfig, ["--data.release.radius", "-0.01"], "EarlierRelease needs radius >= 0"),
    (EvaluateConfig, ["--expert", "[aware]", "--max_episode_steps", "0"], "--max_episode_steps must be >= 1"),
    (EvaluateConfig, ["--expert", "[aware]", "--tasks", "[10]"], "--tasks"),
    (EvaluateConfig, ["--expert", "[aware]", "--video_cells", "[0:J9-w0.5]"], "--video_cells"),
    (EvaluateConfig, ["--expert", "[aware]", "--submitit_option", "[partition]"], "--submitit_option"),
    (EvaluateConfig, ["--expert", "[aware]", "--beside_paper", "[expert-aware=expert]"], "--beside_paper"),
    (EvaluateConfig, [], "nothing to evaluate"),
    (EvaluateConfig, ["--expert", "[aware]", "--device", "tpu"], "--device must be auto, cpu, cuda, cuda:<index> or mps"),
    (CollectConfig, ["--policy", "checkpoints/base", "--device", "tpu"], "--device must be auto, cpu, cuda, cuda:<index> or mps"),
    (CollectConfig, ["--expert_labels", "true"], "--expert_labels labels a policy's rollouts: give --policy too"),
    (CollectConfig, ["--policy", "checkpoints/base", "--expert_labels", "true", "--expert_share", "1.5"], "--expert_share"),
    (EvaluateConfig, ["--expert", "[aware]", "--precision", "fp16"], "--precision must be one of"),
    (BCFinetuneConfig, ["--train.device", "cuda:x"], "--train.device must be"),
    (BCFinetuneConfig, ["--train.precision", "fp16"], "--train.precision must be one of"),
    (BCFinetuneConfig, ["--eval.device", "gpu"], "--eval.device must be"),
    (PretrainConfig, ["--train.device", "tpu"], "--train.device must be"),
]


@pytest.mark.parametrize(("config_class", "args", "message"), FLAG_MATRIX, ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_a_bad_flag_stops_the_recipe_at_parse_time_naming_the_flag(config_class, args, message):
    with pytest.raises(SystemExit, match=message):
        parse_config(config_class, args)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--refine.weakness", "[1.5, 2]"], "--refine.weakness"),
        (["--refine.group_size", "3"], "group_size >= 2 dividing episodes_per_iteration"),
        (["--refine.num_degraded", "[8]"], "--refine.num_degraded"),
        (["--eval.episodes_per_cell", "21"], "--eval.first_init_state with --eval.episodes_per_cell"),
        (["--refine.device", "tpu"], "--refine.device must be"),
        (["--refine.precision", "int8"], "--refine.precision must be one of"),
        (["--algorithm", "sac"], "--algorithm must be one of"),
        (["--residual.scale", "0"], "residual scale must lie in"),
        (["--residual.steps_per_env", "0"], "--residual.steps_per_env must be >= 1"),
    ],
)
def test_rl_refine_refuses_bad_settings_before_its_first_evaluation(health_checkpoint, args, message):
    with pytest.raises(SystemExit, match=message):
        parse_config(RLRefineConfig, ["--checkpoint", str(health_checkpoint), *args])


def test_rl_refine_without_a_checkpoint_says_which_command_makes_it(tmp_path):
    with pytest.raises(SystemExit, match=r"python recipes/bc_finetune.py"):
        parse_config(RLRefineConfig, ["--checkpoint", str(tmp_path / "missing")])
    blind = _fake_checkpoint(tmp_path / "base", use_health=False)
    with pytest.raises(SystemExit, match="health-blind"):
        parse_config(RLRefineConfig, ["--checkpoint", str(blind)])


def test_rl_refine_evaluates_from_the_eval_split_and_its_projection_stays_valid(health_checkpoint):
    config = parse_config(
        RLRefineConfig,
        ["--checkpoint", str(health_checkpoint), "--refine.group_size", "3", "--refine.episodes_per_iteration", "12"],
    )
    assert config.eval.first_init_state == EVAL_INIT_STATES.start
    target = config.projection_target()
    assert (target.group_size, target.iterations, target.max_episode_steps) == (3, RefineConfig().iterations, 220)
    assert target.episodes_per_iteration % 3 == 0 and target.episodes_per_iteration >= RefineConfig().episodes_per_iteration


def test_evaluate_starts_on_the_eval_split_and_creates_nothing_while_validating(tmp_path):
    config = parse_config(EvaluateConfig, ["--expert", "[aware]", "--out", str(tmp_path / "eval")])
    assert config.first_init_state == EVAL_INIT_STATES.start
    with pytest.raises(SystemExit):
        parse_config(EvaluateConfig, ["--expert", "[aware]", "--max_episode_steps", "0", "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()


def test_evaluate_warns_when_a_checkpoint_plays_training_starts(recwarn):
    checkpoint = Path(__file__).resolve().parents[1] / "checkpoints" / "base"
    parse_config(EvaluateConfig, ["--expert", "[aware]", "--first_init_state", "0"])
    assert not [w for w in recwarn if "evaluation split" in str(w.message)]
    with pytest.warns(UserWarning, match="outside the evaluation split"):
        parse_config(EvaluateConfig, ["--checkpoint", f"[base={checkpoint}]", "--first_init_state", "0"])


@pytest.mark.parametrize("plan", ["paper", "grid", "random", "healthy"])
def test_collect_plans_start_from_the_training_split(plan):
    config = parse_config(CollectConfig, ["--plan", plan, "--episodes", "200"])
    assert {spec.init_state_id for spec in config.build_plan()} <= set(TRAIN_INIT_STATES)
