"""Refine a health-conditioned BC policy on-policy under random health vectors: a per-step residual, or chunk-level PPO.

    python recipes/rl_refine.py                                  # chunk-level PPO / GRPO, the CPU run (RefineConfig's defaults)
    python recipes/rl_refine.py --refine.advantage gae --refine.shaping_coef 1.0   # PPO + GAE, dense shaping
    python recipes/rl_refine.py --algorithm residual_ppo         # a per-step residual on the frozen policy (ResidualPPOConfig)
    python recipes/rl_refine.py --algorithm residual_ppo --residual.gate_healthy true   # the healthy arm keeps BC exactly
    python recipes/rl_refine.py --algorithm residual_sac         # the residual off-policy, expert prior data (ResidualSACConfig)
    python recipes/rl_refine.py --config_path recipes/configs/rl_refine/tiny.yaml --eval.episodes_per_cell 0   # a smoke test
    python recipes/rl_refine.py --checkpoint CKPT --output outputs/rl_x --refine.num_envs 8
    python recipes/rl_refine.py --help                           # every setting (hvla/configs/rl_refine.py)

It (1) takes the health-conditioned checkpoint (``--checkpoint``, default the final model of
``recipes/bc_finetune.py``'s defaults; run that recipe first), (2) evaluates it on a degraded grid
(evaluation init states from 30, under ``<output>/evaluation``), (3) refines it: every episode
draws a task, a training init state (0..29) and a health vector (one or two joints, weakness
uniform in [0.2, 0.95], 10% healthy). ``residual_ppo`` keeps the policy frozen and
trains a per-step residual on batched arms with GAE and an asymmetric critic (``--residual.*``,
``hvla.trainers.residual``); ``residual_sac`` trains that residual with SAC, half of every batch
from the scripted expert's transitions (RLPD, ``--sac.*``, ``hvla.trainers.residual_sac``); ``chunk_ppo`` (default) makes one decision per 8-step chunk, with GRPO-style
group advantages (``--refine.advantage group``) or GAE with a value head (``gae``), and updates the
Health Projector, the action queries and the RL heads (``--refine.*``, ``hvla.trainers.rl``). Both
resume from ``<output>/latest``. (4) It evaluates the refined policy on the same grid, prints both
and writes tables, ``cells.csv`` and heatmaps under ``<output>/evaluation``, and (5) prints the
measured speed (for ``chunk_ppo`` with the wall time projected for the CPU run's length).
"""

import json

import pandas as pd
import torch

import hvla  # noqa: F401  (headless rendering)
from hvla.configs import parse_config
from hvla.configs.rl_refine import RLRefineConfig
from hvla.envs.health_transforms import PAPER_WEAKNESS_LEVELS
from hvla.evaluation import (
    Agent,
    ResidualAgent,
    comparison_table,
    evaluate_grid,
    keep_or_discard,
    paired_differences,
    paper_conditions,
    to_markdown,
    write_report,
)
from hvla.keys import CHUNK_SIZE
from hvla.modules import HealthConditionedVLA
from hvla.trainers.residual import train_residual
from hvla.trainers.residual_sac import train_residual_sac
from hvla.trainers.rl import RefineConfig, refine


def evaluate_models(agents: list[Agent], config: RLRefineConfig) -> pd.DataFrame:
    """Healthy plus every task x joint x paper level, on evaluation init states (resumes under <output>/evaluation)."""
    evaluation = config.eval
    return evaluate_grid(
        agents,
        paper_conditions(evaluation.joints, PAPER_WEAKNESS_LEVELS),
        config.output / "evaluation",
        episodes_per_cell=evaluation.episodes_per_cell,
        workers=evaluation.workers,
        first_init_state=evaluation.first_init_state,
    )


def print_projection(history: list[dict[str, float]], run: RefineConfig, target: RefineConfig) -> None:
    """Measured speed, and the wall time of ``target`` if every episode ran to its step limit (an upper bound)."""
    collect_s = sum(r["collect_s"] for r in history)
    env_steps = sum(r["env_steps"] for r in history)
    decision_epochs = run.ppo_epochs * sum(r["trained_decisions"] for r in history)
    print(
        f"\nmeasured over {len(history)} iteration(s), {run.num_envs} env(s), {torch.get_num_threads()} torch thread(s): "
        f"{env_steps / collect_s:.1f} env steps/s collecting (policy inference included)"
    )
    if decision_epochs == 0:
        print("no update was measured (every group was uniform): measure with more iterations or --refine.advantage gae")
        return
    per_decision_epoch = sum(r["update_s"] for r in history) / decision_epochs
    max_decisions = -(-target.max_episode_steps // CHUNK_SIZE)
    per_episode = target.max_episode_steps * collect_s / env_steps + max_decisions * target.ppo_epochs * per_decision_epoch
    hours = target.iterations * target.episodes_per_iteration * per_episode / 3600
    print(
        f"{per_decision_epoch * 1e3:.0f} ms per decision and PPO epoch updating; projected for {target.iterations} "
        f"iterations x {target.episodes_per_iteration} episodes, {target.ppo_epochs} PPO epochs: "
        f"at most {per_episode:.1f} s per episode, {hours:.1f} h"
    )


def training_summary(history: list[dict[str, float]]) -> str:
    """The exploring policy's success in each half of the run, the log-std at its ends and the median approximate KL
    (PPO) or the last entropy temperature (SAC)."""
    half = len(history) // 2

    def success(records: list[dict[str, float]]) -> float:
        records = [r for r in records if r["episodes"]]
        return 100 * sum(r["success_rate"] * r["episodes"] for r in records) / max(1, sum(r["episodes"] for r in records))

    kl = pd.Series([r["kl_approx"] for r in history if "kl_approx" in r], dtype=float)
    alpha = [r["alpha"] for r in history if "alpha" in r]
    update = f"median approximate KL {kl.median():.3f}" if alpha == [] else f"entropy temperature {alpha[-1]:.4f}"
    return (
        f"training success {success(history[:half]):.1f}% (first half) -> {success(history[half:]):.1f}% (second half); "
        f"log-std {history[0]['log_std']:.2f} -> {history[-1]['log_std']:.2f}; {update}"
    )


def main(config: RLRefineConfig) -> None:
    torch.set_num_threads(config.threads)
    policy = HealthConditionedVLA.from_pretrained(config.checkpoint)
    config.output.mkdir(parents=True, exist_ok=True)
    bc = config.eval.agent(config.checkpoint, "bc")
    if config.eval.enabled:
        evaluate_models([bc], config)

    if config.algorithm in ("residual_ppo", "residual_sac"):
        train, settings = (
            (train_residual, config.residual) if config.algorithm == "residual_ppo" else (train_residual_sac, config.sac)
        )
        result = train(policy, settings, config.output, logger_type=config.logger)
        refined: Agent = ResidualAgent(bc, result.residual_dir, "rl")
        print(f"trained the residual {result.iterations} iterations; residual in {result.residual_dir}")
    else:
        result = refine(policy, config.refine, config.output, trainable=config.trainable, logger_type=config.logger)
        refined = config.eval.agent(result.model_dir, "rl")
        print(f"refined {result.iterations} iterations; model in {result.model_dir}")
    print(training_summary(result.history))

    if config.eval.enabled:
        records = evaluate_models([bc, refined], config)
        write_report(records, config.output / "evaluation", ["bc", "rl"], PAPER_WEAKNESS_LEVELS, config.eval.joints)
        print(f"tables, cells.csv and heatmaps: {config.output / 'evaluation'}")
        print(to_markdown(comparison_table(records, ["bc", "rl"], PAPER_WEAKNESS_LEVELS, config.eval.joints)))
        degraded = records[records["condition"] != "healthy"].groupby("model")["success"]
        if config.eval.joints:
            rates, counts = degraded.mean() * 100, degraded.size()
            print(f"degraded grid: bc {rates['bc']:.1f}% -> rl {rates['rl']:.1f}% ({counts['rl']} episodes each)")
        decision = keep_or_discard(paired_differences(records, "rl", "bc"))
        kept = refined if decision.keep else bc
        (config.output / "decision.json").write_text(
            json.dumps({"kept": kept.name, "reason": decision.reason, "policy": kept.identity()}, indent=2, default=str)
        )
        print(
            f"{'keep' if decision.keep else 'discard'} the refined policy: {decision.reason} ({config.output / 'decision.json'})"
        )
    if config.algorithm == "chunk_ppo":
        print_projection(result.history, config.refine, config.projection_target())
    else:
        steps, seconds = sum(r["env_steps"] for r in result.history), sum(r["collect_s"] for r in result.history)
        print(
            f"collected {steps} env steps at {steps / seconds:.0f} env steps/s ({settings.num_envs} arms, chunk policy included)"
        )


if __name__ == "__main__":
    main(parse_config(RLRefineConfig))
