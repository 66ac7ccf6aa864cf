"""Fit a :class:`~hvla.modules.HealthEstimator` to the true health, and measure what it gets right.

The data are frames of recorded episodes (:class:`~hvla.agents.ProprioEpisodes`), each with its
proprioception window and the health in force at that frame (healthy before an onset). The
measures: the error per joint and weakness once the estimate has had time to settle, the steps
an onset takes to be seen, and the error by how much the joint moved in the window (a joint at
rest shows nothing of its weakness).
"""

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tqdm import tqdm

from hvla.agents.episodes import EpisodeJob, EpisodeRunnerFactory, EpisodeStart, play_job
from hvla.evaluation.executors import make_executor, run_jobs
from hvla.health import NUM_JOINTS
from hvla.keys import HEALTH_ESTIMATE_KEY, HEALTH_KEY, PROPRIO_WINDOW_KEY
from hvla.modules import HealthEstimator, HealthLatch

#: Steps after an episode's start or an onset before its frames count as steady state.
SETTLE_STEPS = 20
#: How close the estimate must come to the truth after an onset (the issue's goal).
ONSET_TOLERANCE = 0.15
WEAKNESS_BINS = (0.0, 0.3, 0.6, 1.0)
#: Joint excursion over the window (rad) that splits "at rest" from "moving", and the bins of the motion table.
MOTION_BINS = (0.0, 0.005, 0.02, 0.05, np.inf)


@dataclass(frozen=True)
class FitConfig:
    """How the estimator is fitted (Adam on smooth L1 to the true health)."""

    steps: int = 6000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0


def frames_of(rollout: TensorDictBase, episode: int, onset_step: int | None) -> TensorDict:
    """One [T] rollout's frames: the window after each step, the health in force then, and where they come from."""
    steps = rollout.shape[0]
    success = bool(rollout["next", "success"].any())
    return TensorDict(
        window=rollout["next", *PROPRIO_WINDOW_KEY],
        health=rollout["next", *HEALTH_KEY],
        episode=torch.full((steps,), episode),
        step=torch.arange(1, steps + 1),
        onset=torch.full((steps,), -1 if onset_step is None else onset_step),
        success=torch.full((steps,), success),
        batch_size=[steps],
    )


def record_frames(
    starts: Sequence[EpisodeStart],
    factory: EpisodeRunnerFactory,
    workers: int = 1,
    folder: Path = Path("."),
    progress: bool = False,
) -> TensorDict:
    """Play ``starts`` with the runner ``factory`` builds (on ``workers`` processes, inline for one); their frames."""
    executor = make_executor("inline" if workers == 1 else "process", workers, folder)
    try:
        jobs = [EpisodeJob(factory, start) for start in starts]
        played = tqdm(run_jobs(executor, play_job, jobs, ordered=True), total=len(jobs), unit="episode", disable=not progress)
        parts = [frames_of(rollout, index, getattr(job.start, "onset_step", None)) for index, (job, rollout) in enumerate(played)]
    finally:
        executor.close()
    return torch.cat(parts)


def fit(estimator: HealthEstimator, frames: TensorDict, config: FitConfig = FitConfig()) -> list[float]:
    """Set the estimator's normalisation from ``frames`` and fit it to their health; the loss of every step."""
    generator = torch.Generator().manual_seed(config.seed)
    torch.manual_seed(config.seed)
    net = estimator.net
    net.set_normalization(frames["window"])
    optimizer = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, config.steps)
    net.train()
    losses = []
    for _ in range(config.steps):
        index = torch.randint(len(frames), (config.batch_size,), generator=generator)
        estimated = net.estimated
        loss = F.smooth_l1_loss(net(frames["window"][index])[:, estimated], frames["health"][index][:, estimated], beta=0.05)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        losses.append(loss.item())
    estimator.eval()
    return losses


@torch.no_grad()
def estimate(estimator: HealthEstimator, frames: TensorDict, batch_size: int = 4096) -> torch.Tensor:
    """The estimate [N, 7] of every frame."""
    return torch.cat([estimator.net(frames["window"][i : i + batch_size]) for i in range(0, len(frames), batch_size)])


@torch.no_grad()
def held(frames: TensorDict, estimates: torch.Tensor, confirm_steps: int) -> torch.Tensor:
    """``estimates`` [N, 7] as a :class:`~hvla.modules.HealthLatch` of ``confirm_steps`` passes them on,
    each episode of ``frames`` (:func:`frames_of`: consecutive, steps from 1) stepped in order."""
    episodes, row = torch.unique_consecutive(frames["episode"], return_inverse=True)
    step = frames["step"] - 1
    padded = estimates.new_ones(len(episodes), int(step.max()) + 1, NUM_JOINTS)
    padded[row, step] = estimates
    latch, out = HealthLatch(confirm_steps), torch.empty_like(padded)
    for t in range(padded.shape[1]):
        inputs = TensorDict({HEALTH_ESTIMATE_KEY: padded[:, t], "is_init": torch.full((len(episodes), 1), t == 0)}, [len(episodes)])
        out[:, t] = latch(inputs)[HEALTH_ESTIMATE_KEY]
    return out[row, step]


def _long_table(frames: TensorDict, estimates: torch.Tensor) -> pd.DataFrame:
    """One row per (frame, joint): truth, estimate, steps since the health last changed, joint excursion in the window."""
    steps, onset = frames["step"].numpy(), frames["onset"].numpy()
    since_change = np.where((onset >= 0) & (steps > onset), steps - onset, steps)
    joint_pos = frames["window"][..., :NUM_JOINTS].numpy()  # a frame starts with joint_pos
    excursion = joint_pos.max(axis=1) - joint_pos.min(axis=1)
    count = len(frames)
    return pd.DataFrame(
        {
            "episode": np.repeat(frames["episode"].numpy(), NUM_JOINTS),
            "step": np.repeat(steps, NUM_JOINTS),
            "onset": np.repeat(onset, NUM_JOINTS),
            "since_change": np.repeat(since_change, NUM_JOINTS),
            "success": np.repeat(frames["success"].numpy(), NUM_JOINTS),
            "joint": np.tile(np.arange(NUM_JOINTS), count),
            "health": frames["health"].numpy().reshape(-1),
            "estimate": estimates.numpy().reshape(-1),
            "excursion": excursion.reshape(-1),
        }
    ).assign(error=lambda t: (t["estimate"] - t["health"]).abs(), weakness=lambda t: 1.0 - t["health"])


def _weakness_bin(weakness: pd.Series) -> pd.Series:
    labels = ["healthy"] + [f"w in ({low:g}, {high:g}]" for low, high in zip(WEAKNESS_BINS[:-1], WEAKNESS_BINS[1:], strict=True)]
    bins = pd.cut(weakness, [-1.0, 1e-6, *WEAKNESS_BINS[1:]], labels=labels)
    return bins.astype(str)


def error_by_joint(frames: TensorDict, estimates: torch.Tensor) -> pd.DataFrame:
    """Steady-state mean absolute error per joint and weakness bin, over its degraded frames and over all
    (frames ``SETTLE_STEPS`` after a start or onset)."""
    table = _long_table(frames, estimates)
    steady = table[table["since_change"] >= SETTLE_STEPS].assign(weakness_bin=lambda t: _weakness_bin(t["weakness"]))
    summary = steady.groupby(["joint", "weakness_bin"])["error"].agg(mae="mean", frames="size").reset_index()
    degraded = steady[steady["weakness"] > 0].groupby("joint")["error"].agg(mae="mean", frames="size").reset_index()
    overall = steady.groupby("joint")["error"].agg(mae="mean", frames="size").reset_index()
    parts = [summary, degraded.assign(weakness_bin="degraded"), overall.assign(weakness_bin="all")]
    return pd.concat(parts).sort_values(["joint", "weakness_bin"]).reset_index(drop=True)


def error_by_episode(frames: TensorDict, estimates: torch.Tensor) -> pd.DataFrame:
    """Per held-out episode and degraded joint: its weakness, onset, success, steady-state frames and mean
    absolute error there, and how far the joint moved in them: where the per-joint error comes from."""
    table = _long_table(frames, estimates)
    steady = table[(table["since_change"] >= SETTLE_STEPS) & (table["health"] < 1.0)]
    return (
        steady.groupby(["episode", "joint"])
        .agg(
            weakness=("weakness", "first"),
            onset=("onset", "first"),
            success=("success", "first"),
            frames=("error", "size"),
            mae=("error", "mean"),
            mean_excursion=("excursion", "mean"),
        )
        .reset_index()
    )


def onset_lags(frames: TensorDict, estimates: torch.Tensor, tolerance: float = ONSET_TOLERANCE) -> pd.DataFrame:
    """Per onset episode and degraded joint: the steps after the onset until the estimate first comes within
    ``tolerance`` of the truth (NaN: never before the episode ended)."""
    table = _long_table(frames, estimates)
    after = table[(table["onset"] >= 0) & (table["step"] > table["onset"]) & (table["health"] < 1.0)]
    rows = []
    for (episode, joint), part in after.groupby(["episode", "joint"]):
        within = part.loc[part["error"] <= tolerance, "since_change"]
        rows.append(
            {
                "episode": episode,
                "joint": joint,
                "weakness": part["weakness"].iloc[0],
                "steps_observed": int(part["since_change"].max()),
                "lag": float(within.min()) if len(within) else np.nan,
                "success": bool(part["success"].iloc[0]),
            }
        )
    return pd.DataFrame(rows, columns=["episode", "joint", "weakness", "steps_observed", "lag", "success"])


def onset_lag_summary(lags: pd.DataFrame, within: int = SETTLE_STEPS) -> pd.DataFrame:
    """Per joint: onsets seen, median lag, and the share within ``within`` steps."""
    return (
        lags.groupby("joint")
        .agg(
            onsets=("lag", "size"),
            median_lag=("lag", "median"),
            share_within=("lag", lambda lag: float((lag <= within).mean())),
        )
        .reset_index()
    )


def error_by_motion(frames: TensorDict, estimates: torch.Tensor) -> pd.DataFrame:
    """Mean absolute error on degraded joints by how far the joint moved in the window (what cannot be seen)."""
    table = _long_table(frames, estimates)
    degraded = table[table["health"] < 1.0]
    bins = pd.cut(degraded["excursion"], MOTION_BINS, right=False).astype(str)
    return degraded.groupby(bins)["error"].agg(mae="mean", frames="size").rename_axis("excursion_rad").reset_index()


def plot_onsets(frames: TensorDict, estimates: torch.Tensor, path: Path, examples: int = 3) -> Path:
    """Left: the mean error on the degraded joints against steps since the onset; right: examples of the
    true health and the estimate of a degraded joint, with the episode's success."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = _long_table(frames, estimates)
    onsets = table[(table["onset"] >= 0) & (table.groupby(["episode", "joint"])["health"].transform("min") < 1.0)]
    onsets = onsets.assign(relative=onsets["step"] - onsets["onset"])
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    curve = onsets.groupby("relative")["error"].mean()
    left.plot(curve.index, curve.values)
    left.axvline(0, color="grey", linestyle=":")
    left.axhline(ONSET_TOLERANCE, color="red", linestyle="--", label=f"{ONSET_TOLERANCE}")
    left.set(
        xlabel="steps since the onset",
        ylabel="mean |estimate - true h|, degraded joints",
        title=f"{onsets['episode'].nunique()} onset episodes",
    )
    left.legend()
    for episode in list(dict.fromkeys(onsets["episode"]))[:examples]:
        part = onsets[onsets["episode"] == episode]
        joint = int(part.loc[part["health"].idxmin(), "joint"])
        part = part[part["joint"] == joint]
        label = f"ep {episode} J{joint} ({'success' if part['success'].iloc[0] else 'failure'})"
        line = right.plot(part["relative"], part["estimate"], label=label)[0]
        right.plot(part["relative"], part["health"], color=line.get_color(), linestyle="--")
    right.axvline(0, color="grey", linestyle=":")
    right.set(xlabel="steps since the onset", ylabel="h (dashed: true, solid: estimate)", ylim=(-0.05, 1.05))
    right.legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def write_estimate_report(frames: TensorDict, estimates: torch.Tensor, folder: Path) -> dict[str, pd.DataFrame]:
    """The measures of ``estimates`` on ``frames`` as CSVs and the onset plot under ``folder``; the tables by file stem."""
    folder.mkdir(parents=True, exist_ok=True)
    lags = onset_lags(frames, estimates)
    tables = {
        "per_joint_error": error_by_joint(frames, estimates),
        "per_episode_error": error_by_episode(frames, estimates),
        "onset_lags": lags,
        "onset_lag_summary": onset_lag_summary(lags),
        "error_by_motion": error_by_motion(frames, estimates),
    }
    for stem, table in tables.items():
        table.to_csv(folder / f"{stem}.csv", index=False)
    plot_onsets(frames, estimates, folder / "onset_plot.png")
    return tables
