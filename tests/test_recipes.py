"""The recipes' command lines: what the main job runs when no flag is given."""

import importlib.util
from pathlib import Path

import pytest

from hvla.modules import PAPER_TRAINABLE_GROUPS

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bc_finetune_default_method_is_the_residual_with_two_dagger_rounds():
    args = load_recipe("bc_finetune").parse_args([])
    assert args.method == "residual-dagger"
    assert args.trainable == ["health_projector", "health_residual"]
    assert (args.health_residual, args.healthy_anchored, args.unclipped_targets, args.dagger_rounds) == (True, True, True, 2)
    assert args.config == "cpu"


def test_bc_finetune_paper_method_trains_the_projector_and_action_queries_on_expert_data():
    args = load_recipe("bc_finetune").parse_args(["--method", "paper"])
    assert args.trainable == list(PAPER_TRAINABLE_GROUPS) == ["health_projector", "action_queries"]
    assert (args.health_residual, args.healthy_anchored, args.unclipped_targets, args.dagger_rounds) == (False, False, False, 0)


def test_bc_finetune_flags_override_the_method():
    recipe = load_recipe("bc_finetune")
    args = recipe.parse_args(["--method", "paper", "--healthy-anchored", "--trainable", "health_projector", "--dagger-rounds", "1"])
    assert (args.trainable, args.healthy_anchored, args.health_residual, args.dagger_rounds) == (["health_projector"], True, False, 1)
    args = recipe.parse_args(["--no-unclipped-targets", "--dagger-rounds", "0"])
    assert (args.unclipped_targets, args.dagger_rounds, args.health_residual) == (False, 0, True)


def test_bc_finetune_refuses_training_a_residual_it_does_not_have(capsys):
    with pytest.raises(SystemExit):
        load_recipe("bc_finetune").parse_args(["--no-health-residual"])
    assert "--trainable health_residual needs the residual" in capsys.readouterr().err


@pytest.mark.parametrize("dagger_flags", [["--dagger-policy-first"], ["--expert-share", "0.8"]])
def test_bc_finetune_refuses_dagger_settings_without_dagger_rounds(capsys, dagger_flags):
    with pytest.raises(SystemExit):
        load_recipe("bc_finetune").parse_args(["--method", "paper", *dagger_flags])
    assert "set DAgger rounds" in capsys.readouterr().err
    args = load_recipe("bc_finetune").parse_args(dagger_flags)
    assert args.dagger_rounds == 2 and args.expert_share == (0.8 if "--expert-share" in dagger_flags else 0.5)
