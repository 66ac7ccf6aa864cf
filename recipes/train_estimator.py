"""Record episodes under random health and fit a HealthEstimator to the true health of every frame.

    python recipes/train_estimator.py                                   # expert episodes, the defaults
    python recipes/train_estimator.py --episodes 40 --validation_episodes 10 --fit.steps 200   # a quick look
    python recipes/train_estimator.py --policy checkpoints/health_residual_dagger --policy_share 0.1
    python recipes/train_estimator.py --policy checkpoints/health_broad_head --policy_estimator checkpoints/health_estimator
    python recipes/train_estimator.py --help                            # every setting (hvla/configs/train_estimator.py)

Episodes start from random tasks and training init states under --health (single and several
joints, continuous weakness, onsets mid-episode), played by the scripted expert (or, for
--policy_share of them, by --policy told the truth, or acting on --policy_estimator's estimate:
a DAgger round for the estimator) with DART noise on the executed actions so
the arm moves in many directions. Each frame's label is the health in force at that frame.
Writes the estimator to <output>/model (``HealthEstimator.from_pretrained``; ``recipes/evaluate.py
--health "[truth, estimated=<output>/model]"`` acts on it) and, from held-out episodes on the
evaluation init states, <output>/report: the steady-state error per joint and weakness, the lag
after onsets, the error by joint motion, the loss curve and an onset plot (with --latch N, the same
for the estimate a HealthLatch of N confirm steps holds, in <output>/report/held); with --policy, also
that policy acting on the new estimate through --onset_examples held-out onsets (policy_onset_plot.png).
"""

import time

import pandas as pd
import torch

import hvla  # noqa: F401  (headless rendering)
from hvla.agents import ProprioEpisodes
from hvla.configs import parse_config
from hvla.configs.train_estimator import TrainEstimatorConfig
from hvla.modules import HealthEstimator
from hvla.trainers.estimator import estimate, fit, held, plot_onsets, record_frames, write_estimate_report


def main(config: TrainEstimatorConfig) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(config.seed)
    start = time.perf_counter()
    expert = ProprioEpisodes(config.estimator.window, backend=config.env)
    plan, policy_episodes = config.training_plan(), config.policy_episodes
    parts = [record_frames(plan[policy_episodes:], expert, config.workers, config.output, progress=True)]
    if policy_episodes:
        policy = ProprioEpisodes(config.estimator.window, config.policy, config.env, health_estimator=config.policy_estimator)
        parts.append(record_frames(plan[:policy_episodes], policy, config.workers, config.output, progress=True))
    train = torch.cat(parts)
    held_out = record_frames(config.validation_plan(), expert, config.workers, config.output, progress=True)
    print(f"recorded {len(train)} training and {len(held_out)} held-out frames in {time.perf_counter() - start:.0f} s")

    estimator = HealthEstimator(config.estimator)
    losses = fit(estimator, train, config.fit)
    estimator.save_pretrained(config.output / "model")
    print(
        f"fitted in {config.fit.steps} steps: loss {sum(losses[:50]) / 50:.4f} -> {sum(losses[-50:]) / 50:.4f}; "
        f"saved to {config.output / 'model'}"
    )

    report = config.output / "report"
    estimates = estimate(estimator, held_out)
    measured = {"the estimate": (report, estimates)}
    if config.latch is not None:
        measured[f"the estimate held by HealthLatch({config.latch})"] = (report / "held", held(held_out, estimates, config.latch))
    reports = {name: write_estimate_report(held_out, values, folder) for name, (folder, values) in measured.items()}
    for name, tables in reports.items():
        per_joint = tables["per_joint_error"]
        for rows in ("degraded", "healthy"):
            mae = per_joint[per_joint["weakness_bin"] == rows].set_index("joint")["mae"]
            print(f"{name}: steady-state MAE per joint, {rows} frames (held out):", " ".join(f"J{j} {e:.3f}" for j, e in mae.items()))
        print(tables["onset_lag_summary"].round(2).to_string(index=False))
    print(reports["the estimate"]["error_by_motion"].round(3).to_string(index=False))
    pd.DataFrame({"step": range(1, len(losses) + 1), "loss": losses}).to_csv(report / "loss.csv", index=False)
    onset_plan = config.policy_onset_plan()
    if onset_plan:
        acting = ProprioEpisodes(config.estimator.window, config.policy, config.env, health_estimator=config.output / "model")
        played = record_frames(onset_plan, acting, config.workers, config.output, progress=True)
        plot_onsets(played, estimate(estimator, played), report / "policy_onset_plot.png", examples=len(onset_plan))
    print(f"report in {report}; {time.perf_counter() - start:.0f} s in all")


if __name__ == "__main__":
    main(parse_config(TrainEstimatorConfig))
