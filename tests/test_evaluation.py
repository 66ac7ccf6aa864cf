"""The evaluation protocol on a tiny grid: records, resume, determinism, tables, plots, videos, executors."""

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pytest
import torch

from hvla.evaluation import (
    DEGRADED_POOL,
    RECORDS_FILE,
    CheckpointAgent,
    Condition,
    EpisodeRunner,
    ExpertAgent,
    beside_the_paper,
    beside_the_paper_markdown,
    comparison_table,
    episode_seed,
    evaluate,
    fisher_exact_p,
    grid_episodes,
    keep_or_discard,
    make_executor,
    mcnemar_exact_p,
    onset_conditions,
    paired_by_suite,
    paired_differences,
    paper_cells,
    paper_conditions,
    per_joint_table,
    read_records,
    record_suites,
    suites_table,
    to_latex,
    to_markdown,
    wilson_interval,
    write_report,
)
from hvla.evaluation.code_version import episode_code_version, source_digest
from hvla.modules import ActionHeadConfig, CompactBackboneConfig, HealthConditionedVLA, HealthVLAConfig, weights_digest

TASKS = (0, 1)
#: Healthy, and an elbow at w = 0.5, where the health-aware expert succeeds in some episodes and fails in others.
CONDITIONS = (Condition(), Condition.single(3, 0.5))
EPISODES = 2
MAX_STEPS = 100
RECORD_COLUMNS = ["model", "task", "condition", "episode", "seed", "success", "steps"]


def tiny_checkpoint(directory: Path) -> Path:
    torch.manual_seed(0)
    config = HealthVLAConfig(
        backbone=CompactBackboneConfig(width=32, num_layers=1, num_heads=2, image_size=32, patch_size=16, vocab_size=64),
        head=ActionHeadConfig(width=32, num_blocks=1),
        health_hidden_dim=16,
    )
    HealthConditionedVLA(config).save_pretrained(directory)
    return directory


def run(out: Path, agents, executor: str = "inline", workers: int = 1, seed: int = 0, per_job: int = 4, **kwargs):
    episodes = grid_episodes(CONDITIONS, TASKS, EPISODES, run_seed=seed)
    pool = make_executor(executor, workers, out / "submitit", **kwargs)
    try:
        return evaluate(agents, episodes, out, pool, MAX_STEPS, per_job, video_cells={(0, "healthy")}, progress=False)
    finally:
        pool.close()


def outcomes(out: Path) -> pd.DataFrame:
    records = read_records(out / RECORDS_FILE)[RECORD_COLUMNS]
    return records.sort_values(["model", "task", "condition", "episode"]).reset_index(drop=True)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> tuple[Path, list]:
    """The expert (baseline) and a tiny untrained VLA on 2 tasks x 2 conditions x 2 episodes, in-process."""
    root = tmp_path_factory.mktemp("eval")
    agents = [ExpertAgent(health_aware=True), CheckpointAgent(tiny_checkpoint(root / "tiny"), "tiny")]
    out = root / "run"
    stats = run(out, agents)
    assert [(s.agent, s.episodes, s.skipped) for s in stats] == [("expert-aware", 8, 0), ("tiny", 8, 0)]
    return out, agents


# -- statistics and the grid ------------------------------------------------------------------
def test_wilson_interval_matches_a_hand_computation():
    # 8 of 10, z = 1.959964: centre (0.8 + z^2/20) / (1 + z^2/10), half-width z sqrt(0.016 + z^2/400) / (1 + z^2/10).
    z = 1.959964
    denominator = 1 + z * z / 10
    centre, half = (0.8 + z * z / 20) / denominator, z * np.sqrt(0.016 + z * z / 400) / denominator
    assert wilson_interval(8, 10) == pytest.approx((centre - half, centre + half), abs=1e-6)
    assert wilson_interval(8, 10) == pytest.approx((0.4902, 0.9433), abs=1e-4)
    assert wilson_interval(0, 10) == pytest.approx((0.0, z * z / 10 / denominator), abs=1e-6)
    low, high = wilson_interval(4, 4)
    assert high == 1.0 and low == pytest.approx(4 / (4 + z * z), abs=1e-6)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 4)


def test_grid_fixes_init_states_and_seeds_per_cell():
    conditions = paper_conditions()
    assert len(conditions) == 29 and len(grid_episodes(conditions)) == 2900  # the paper's protocol
    episodes = grid_episodes([Condition.single(1, 0.3)], tasks=[4], episodes_per_cell=52, run_seed=7)
    assert [e.init_state_id for e in episodes[48:]] == [48, 49, 0, 1]
    assert episodes[3].seed == episode_seed(7, 4, "J1-w0.3", 3)
    assert len({e.seed for e in episodes}) == 52
    subset = grid_episodes([Condition(), Condition.single(1, 0.3)], tasks=[2, 4], episodes_per_cell=52, run_seed=7)
    assert [e for e in subset if e.task_id == 4 and e.condition.name == "J1-w0.3"] == episodes  # any subset, same episodes
    assert episode_seed(8, 4, "J1-w0.3", 3) != episodes[3].seed


def test_conditions_are_named_and_validated():
    assert Condition.single(1, 0.3).health == (1.0, 0.7, 1.0, 1.0, 1.0, 1.0, 1.0)
    assert Condition(((3, 0.5), (1, 0.5))).name == "J1-w0.5+J3-w0.5"
    assert onset_conditions([2], [0.7], [40])[0].name == "J2-w0.7-at40"
    with pytest.raises(ValueError, match="joint"):
        Condition.single(7, 0.5)
    with pytest.raises(ValueError, match="weakness"):
        Condition.single(1, 0.0)
    with pytest.raises(ValueError, match="at most once"):
        Condition(((1, 0.3), (1, 0.5)))


def test_bad_input_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        CheckpointAgent(tmp_path)
    with pytest.raises(ValueError, match="unknown executor"):
        make_executor("threads", 2, tmp_path)
    with pytest.raises(ValueError, match="tasks"):
        grid_episodes(CONDITIONS, tasks=[10])


# -- a run: records, tables, plots, videos ----------------------------------------------------
def test_records_hold_every_episode_and_the_expert_solves_healthy_cells(tiny_run):
    out, _ = tiny_run
    records = read_records(out / RECORDS_FILE)
    assert len(records) == 16 and not records.duplicated(["model", "task", "condition", "episode"]).any()
    expected = {e.key: e for e in grid_episodes(CONDITIONS, TASKS, EPISODES)}
    for row in records.itertuples():
        episode = expected[(row.task, row.condition, row.episode)]
        assert (row.init_state, row.seed) == (episode.init_state_id, episode.seed)
        assert 1 <= row.steps <= MAX_STEPS and row.wall_time_s > 0 and row.cpu_time_s > 0
        if not row.success:  # a failure runs to the limit
            assert row.steps == MAX_STEPS
    expert = records[records["model"] == "expert-aware"]
    assert expert.loc[expert["condition"] == "healthy", "success"].all()
    assert expert["health"].tolist()[-1] == "1 1 1 0.5 1 1 1"


def test_exact_mcnemar_matches_a_hand_computation():
    assert mcnemar_exact_p(6, 0) == pytest.approx(2 / 2**6)  # all six discordant pairs one way
    assert mcnemar_exact_p(7, 2) == pytest.approx(2 * (1 + 9 + 36) / 2**9)
    assert mcnemar_exact_p(np.int64(42), np.int64(32)) == pytest.approx(mcnemar_exact_p(42, 32))  # 2**74 overflows int64
    assert mcnemar_exact_p(3, 3) == 1.0 and mcnemar_exact_p(0, 0) == 1.0
    with pytest.raises(ValueError, match="counts must be >= 0"):
        mcnemar_exact_p(-1, 2)


def test_paired_differences_pair_the_same_episodes():
    def records(model: str, outcomes: dict[str, list[bool]]) -> pd.DataFrame:
        rows = [(model, 0, condition, episode, won) for condition, wins in outcomes.items() for episode, won in enumerate(wins)]
        return pd.DataFrame(rows, columns=["model", "task", "condition", "episode", "success"])

    base = records("base", {"healthy": [True, True], "J5-w0.9": [True] * 6 + [False] * 2, "J3-w0.3": [False] * 4})
    ours = records("ours", {"healthy": [True, False], "J5-w0.9": [False] * 8, "J3-w0.3": [True, True, False, False]})
    ours = pd.concat([ours, records("ours", {"J1-w0.5": [True]})])  # an episode the base did not play
    table = paired_differences(pd.concat([base, ours]), "ours", "base").set_index("condition")
    assert list(table.index) == ["healthy", "J5-w0.9", "J3-w0.3", DEGRADED_POOL]
    wrist = table.loc["J5-w0.9"]
    assert (wrist.pairs, wrist.model_successes, wrist.baseline_successes, wrist.only_baseline) == (8, 0, 6, 6)
    assert wrist.p_value == pytest.approx(2 / 2**6)
    pooled = table.loc[DEGRADED_POOL]  # J5 and J3, not the healthy pairs nor the unpaired episode
    assert (pooled.pairs, pooled.only_model, pooled.only_baseline) == (12, 2, 6)
    by_joint = paired_differences(pd.concat([base, ours]), "ours", "base", by_joint=True).set_index("condition")
    assert list(by_joint.index) == ["healthy", "J5-w0.9", "J3-w0.3", "J5 (all levels)", "J3 (all levels)", DEGRADED_POOL]
    assert by_joint.loc["J5 (all levels)"].equals(wrist) and by_joint.loc[DEGRADED_POOL].equals(pooled)
    with pytest.raises(ValueError, match="share no"):
        paired_differences(base, "ours", "base")


def test_tables_say_what_the_records_hold(tiny_run):
    out, _ = tiny_run
    records = read_records(out / RECORDS_FILE)
    written = write_report(records, out, ["expert-aware", "tiny"], levels=[0.5], joints=[3], beside_paper={"tiny": "ours"})
    for name in ["per_joint_expert-aware", "per_joint_tiny", "comparison", "per_task"]:
        assert out / "tables" / f"{name}.md" in written and out / "tables" / f"{name}.tex" in written
    assert {out / "tables" / "beside_paper_tiny.md", out / "tables" / "beside_paper_tiny_per_task.csv"} <= set(written)
    paired = pd.read_csv(out / "tables" / "paired_tiny_vs_expert-aware.csv").set_index("condition")
    assert paired.loc["J3-w0.5", "baseline_successes"] == records.query("model == 'expert-aware' and condition == 'J3-w0.5'")["success"].sum()

    def recomputed(model: str, condition: str) -> tuple[int, int]:
        cell = records[(records["model"] == model) & (records["condition"] == condition)]
        return int(cell["success"].sum()), len(cell)

    table = per_joint_table(records, "expert-aware", [0.5], [3])
    elbow = table.cell(["J3 (Elbow)"], "w=0.5")
    assert (elbow.successes, elbow.episodes) == recomputed("expert-aware", "J3-w0.5")
    healthy = table.cell(["Healthy"], "Avg.")
    assert (healthy.successes, healthy.episodes) == recomputed("expert-aware", "healthy")
    low, high = wilson_interval(*recomputed("expert-aware", "J3-w0.5"))
    rate = 100 * elbow.successes / elbow.episodes
    line = f"| J3 (Elbow) | {rate:.1f} [{100 * low:.1f}, {100 * high:.1f}] |"
    assert line in (out / "tables" / "per_joint_expert-aware.md").read_text()

    comparison = comparison_table(records, ["expert-aware", "tiny"], [0.5], [3])
    tiny, expert = recomputed("tiny", "healthy"), recomputed("expert-aware", "healthy")
    tiny_row = next(row for row in comparison.blocks[-1] if row.labels == ["Healthy", "tiny"])
    assert tiny_row.bold[-1] == (tiny[0] / tiny[1] > expert[0] / expert[1])
    assert r"\multirow{2}{*}{J3 (Elbow)}" in to_latex(comparison)
    assert to_markdown(comparison).count("| J3 (Elbow) |") == 1  # the joint is printed once per block

    per_task = (out / "tables" / "per_task.md").read_text()
    for task in TASKS:  # task rows: the expert's healthy rate per task, recomputed
        cell = records[(records["model"] == "expert-aware") & (records["task"] == task) & (records["condition"] == "healthy")]
        assert f"| {task} | expert-aware | {100 * cell['success'].mean():.0f} |" in per_task

    cells = pd.read_csv(out / "cells.csv")
    pooled = cells[cells["task"].isna() & (cells["model"] == "tiny") & (cells["condition"] == "J3-w0.5")].iloc[0]
    assert (pooled["successes"], pooled["episodes"]) == recomputed("tiny", "J3-w0.5")


def test_a_healthy_only_report_has_no_joint_heatmaps(tiny_run, tmp_path):
    out, _ = tiny_run
    records = read_records(out / RECORDS_FILE)
    healthy = records[records["condition"] == "healthy"]
    written = write_report(healthy, tmp_path, ["expert-aware", "tiny"], levels=[0.5], joints=[])
    plots = {path.name for path in written if path.suffix == ".png"}
    assert plots == {
        "task_condition_expert-aware.png", "task_condition_tiny.png", "difference_tiny_minus_expert-aware_task_condition.png"
    }
    assert "| Healthy |" in (tmp_path / "tables" / "comparison.md").read_text()


def test_a_report_without_paper_cells_writes_only_the_conditions_table(tiny_run, tmp_path):
    """An onset-only run (conditions like J3-w0.5-at60) gets its per-condition table, not empty grids."""
    out, _ = tiny_run
    records = read_records(out / RECORDS_FILE)
    onset = records[records["condition"] == "J3-w0.5"].assign(condition="J3-w0.5-at60")
    written = {path.name for path in write_report(onset, tmp_path, ["expert-aware", "tiny"], levels=[0.5], joints=[3])}
    assert "conditions.md" in written and "| J3-w0.5-at60 |" in (tmp_path / "tables" / "conditions.md").read_text()
    assert not {"comparison.md", "per_task.md", "per_joint_tiny.md"} & written


def _suite_records() -> pd.DataFrame:
    """Two models, 4 episodes on each of healthy, a paper level, a level between, a joint pair and an onset."""
    conditions = {  # name: (num_degraded, weakness, onset_step, successes of a, successes of b)
        "healthy": (0, 1.0, None, 4, 4), "J1-w0.5": (1, 0.5, None, 1, 3), "J1-w0.6": (1, 0.6, None, 0, 4),
        "J0-w0.5+J1-w0.5": (2, 0.5, None, 2, 2), "J1-w0.5-at60": (1, 0.5, 60, 1, 2),
    }
    rows = [
        {"model": model, "agent_id": model, "task": 0, "condition": name, "joint": 1, "num_degraded": degraded,
         "weakness": weakness, "onset_step": onset, "episode": k, "success": k < wins}
        for name, (degraded, weakness, onset, wins_a, wins_b) in conditions.items()
        for model, wins in (("a", wins_a), ("b", wins_b))
        for k in range(4)
    ]
    return pd.DataFrame(rows).astype({"onset_step": "Int64"})


def test_suites_pool_their_conditions_and_pair_their_episodes():
    records = _suite_records()
    suites = record_suites(records, levels=[0.3, 0.5])
    assert dict(zip(records["condition"], suites, strict=True)) == {
        "healthy": "healthy", "J1-w0.5": "paper", "J1-w0.6": "between", "J0-w0.5+J1-w0.5": "multi", "J1-w0.5-at60": "onset",
    }
    table = suites_table(records, ["a", "b"], levels=[0.3, 0.5])
    assert [row.labels[0] for row in table.blocks[0]] == [
        "paper (1 conditions)", "between (1 conditions)", "multi (1 conditions)", "onset (1 conditions)",
        "healthy (1 conditions)",
    ]
    assert (table.cell(["between (1 conditions)"], "b").successes, table.cell(["onset (1 conditions)"], "a").successes) == (4, 1)
    paired = paired_by_suite(records, "b", "a", suites).set_index("condition")
    assert paired.loc["between", ["pairs", "only_model", "only_baseline"]].tolist() == [4, 4, 0]
    assert paired.loc[DEGRADED_POOL, ["pairs", "model_successes", "baseline_successes"]].tolist() == [16, 11, 4]


def test_report_writes_the_suites_table_when_several_suites_were_played(tiny_run, tmp_path):
    out, _ = tiny_run
    records = read_records(out / RECORDS_FILE)
    elbow = records[records["condition"] == "J3-w0.5"]
    onset = elbow.assign(condition="J3-w0.5-at60", onset_step=60)
    written = {path.name for path in write_report(pd.concat([records, onset], ignore_index=True), tmp_path, ["expert-aware", "tiny"], [0.5], [3])}
    assert {"suites.md", "paired_suites_tiny_vs_expert-aware.csv"} <= written
    assert "| onset (1 conditions) |" in (tmp_path / "tables" / "suites.md").read_text()
    written = {path.name for path in write_report(records, tmp_path / "paper_only", ["expert-aware", "tiny"], [0.5], [3])}
    assert "suites.md" not in written  # one suite of degradations: its tables say it all


def test_report_draws_heatmaps_and_films_the_chosen_cells(tiny_run):
    out, _ = tiny_run
    written = write_report(read_records(out / RECORDS_FILE), out, ["expert-aware", "tiny"], levels=[0.5], joints=[3])
    plots = {path.name for path in written if path.suffix == ".png"}
    assert plots == {
        "joint_weakness_expert-aware.png", "joint_weakness_tiny.png",
        "task_condition_expert-aware.png", "task_condition_tiny.png",
        "difference_tiny_minus_expert-aware_joint_weakness.png", "difference_tiny_minus_expert-aware_task_condition.png",
    }
    for name in plots:
        assert (out / "plots" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    records = read_records(out / RECORDS_FILE)
    for model in ("expert-aware", "tiny"):
        steps = records[(records["model"] == model) & (records["task"] == 0) & (records["condition"] == "healthy")]
        with av.open(str(out / "videos" / model / "T0_healthy_ep0.mp4")) as video:
            frames = list(video.decode(video=0))
        image_size = 128 if model == "expert-aware" else 32
        assert (frames[0].width, frames[0].height) == (2 * image_size, image_size)  # agentview | wrist
        assert len(frames) == steps[steps["episode"] == 0]["steps"].item() + 1  # the reset frame, then each step
    assert len(list((out / "videos").rglob("*.mp4"))) == 2


# -- resume, interruption, reproducibility ------------------------------------------------------
def test_rerun_skips_recorded_episodes_and_repairs_a_torn_row(tiny_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(tiny_run[0], out)
    before = outcomes(out)
    assert [s.episodes for s in run(out, tiny_run[1])] == [0, 0]

    path = out / RECORDS_FILE
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:-3]) + lines[-3][:17])  # interrupted: three rows lost, one half-written
    assert len(read_records(path)) == len(lines) - 4  # the torn row is not read
    stats = run(out, tiny_run[1])
    assert [(s.episodes, s.skipped) for s in stats] == [(0, 8), (3, 5)]
    pd.testing.assert_frame_equal(outcomes(out), before)  # replayed rows equal the lost ones
    assert path.read_text().count("\n") == len(lines)


#: Two of these at once evaluate the expert into the same directory (argv[1]) on the tiny grid.
EXPERT_RUN = f"""
import sys
from pathlib import Path
from hvla.evaluation import Condition, ExpertAgent, evaluate, grid_episodes, make_executor
out = Path(sys.argv[1])
episodes = grid_episodes({list(CONDITIONS)!r}, {TASKS}, {EPISODES})
executor = make_executor("inline", 1, out / "submitit")
stats = evaluate([ExpertAgent(health_aware=True)], episodes, out, executor, {MAX_STEPS}, progress=False)
print("played", stats[0].episodes)
"""


def test_runs_into_one_directory_take_turns(tiny_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(tiny_run[0], out)
    before = outcomes(out)
    path = out / RECORDS_FILE
    header, *rows = path.read_text().splitlines(keepends=True)
    expert_rows = [row for row in rows if row.startswith("expert-aware,")]
    path.write_text(header + "".join(row for row in rows if row not in expert_rows[-3:]))  # three episodes missing
    runs = [subprocess.Popen([sys.executable, "-c", EXPERT_RUN, str(out)], stdout=subprocess.PIPE, text=True) for _ in range(2)]
    played = [int(run.communicate()[0].split()[-1]) for run in runs]
    assert sorted(played) == [0, 3]  # the missing episodes played once, by whichever run came first
    pd.testing.assert_frame_equal(outcomes(out), before)


def test_a_run_refuses_records_of_another_run(tiny_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(tiny_run[0], out)
    with pytest.raises(ValueError, match="seed"):
        run(out, tiny_run[1], seed=1)
    held_out = grid_episodes(CONDITIONS, TASKS, EPISODES, first_init_state=40)
    with pytest.raises(ValueError, match="first init state"):
        evaluate(tiny_run[1], held_out, out, make_executor("inline", 1, out), MAX_STEPS, progress=False)


# -- records keyed by agent id: nothing stale, nothing mixed -------------------------------------
def retrain(checkpoint: Path, seed: int) -> None:
    """Save other weights of the same config into ``checkpoint`` (a retrained model at the same path)."""
    policy = HealthConditionedVLA.from_pretrained(checkpoint)
    torch.manual_seed(seed)
    with torch.no_grad():
        for parameter in policy.stage("action_head").parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    policy.save_pretrained(checkpoint)


def tiny_copy(tiny_run, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the tiny run and of its checkpoint (the same weights, so the same agent id)."""
    out, checkpoint = tmp_path / "run", tmp_path / "tiny"
    shutil.copytree(tiny_run[0], out)
    shutil.copytree(tiny_run[1][1].checkpoint, checkpoint)
    return out, checkpoint


def test_another_episode_limit_plays_new_episodes(tiny_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(tiny_run[0], out)
    episodes = grid_episodes(CONDITIONS, TASKS, EPISODES)
    stats = evaluate([tiny_run[1][0]], episodes, out, make_executor("inline", 1, out), 30, progress=False)
    assert (stats[0].episodes, stats[0].skipped) == (8, 0)
    expert = read_records(out / RECORDS_FILE).query("model == 'expert-aware'")
    assert expert.groupby("agent_id").size().tolist() == [8, 8] and expert["steps"].iloc[8:].max() <= 30


def test_a_change_to_the_code_that_plays_episodes_plays_them_afresh(tiny_run, tmp_path, monkeypatch):
    out, checkpoint = tiny_copy(tiny_run, tmp_path)
    agents = [tiny_run[1][0], CheckpointAgent(checkpoint, "tiny")]
    assert [s.episodes for s in run(out, agents)] == [0, 0]
    edited = {**episode_code_version("mujoco"), "code": "0" * 12}
    monkeypatch.setattr("hvla.evaluation.protocol.episode_code_version", lambda backend: edited)
    assert [(s.episodes, s.skipped) for s in run(out, agents)] == [(8, 0), (8, 0)]
    new_ids = set(read_records(out / RECORDS_FILE).groupby("model")["agent_id"].last())
    manifest = json.loads((out / "run.json").read_text())["agents"]
    assert all(manifest[agent]["episode_code"] == edited for agent in new_ids)


def test_an_ensembling_checkpoint_is_its_own_agent_and_plays(tiny_run, tmp_path):
    out, checkpoint = tiny_copy(tiny_run, tmp_path)
    ensembled = CheckpointAgent(checkpoint, "tiny", execute_steps=2, ensemble_decay=0.1)
    assert ensembled.render_every == 2 and ensembled.identity()["ensemble_decay"] == 0.1
    assert [(s.episodes, s.skipped) for s in run(out, [ensembled])] == [(8, 0)]  # not the open-loop agent's records
    with pytest.raises(ValueError, match="tiny: ensemble_decay averages overlapping chunks: set execute_steps"):
        CheckpointAgent(checkpoint, "x", ensemble_decay=0.1)


def test_the_code_digest_reads_code_not_its_docstrings_or_comments(tmp_path):
    module = tmp_path / "pkg" / "module.py"
    module.parent.mkdir()

    def digest_of(source: str) -> str:
        module.write_text(source)
        return source_digest([module.parent], tmp_path)

    plain = digest_of("def gain(x):\n    return 3.0 * x\n")
    assert digest_of('"""A module."""\n\n# a comment\ndef gain(x):\n    """Scaled."""\n    return 3.0 * x  # why\n') == plain
    assert digest_of("def gain(x):\n    return 2.0 * x\n") != plain
    (module.parent / "table.npz").write_bytes(b"data")
    assert digest_of("def gain(x):\n    return 3.0 * x\n") != plain  # other files count by their bytes


def test_a_checkpoint_retrained_in_place_plays_new_episodes(tiny_run, tmp_path):
    out, checkpoint = tiny_copy(tiny_run, tmp_path)
    assert [s.episodes for s in run(out, [CheckpointAgent(checkpoint, "tiny")])] == [0]  # a copy: the same weights
    retrain(checkpoint, seed=1)
    agent = CheckpointAgent(checkpoint, "tiny")
    assert [(s.episodes, s.skipped) for s in run(out, [agent])] == [(8, 0)]
    tiny = read_records(out / RECORDS_FILE).query("model == 'tiny'")
    old_id, new_id = tiny["agent_id"].unique()
    manifest = json.loads((out / "run.json").read_text())["agents"]
    assert manifest[new_id]["weights"] == agent.weights == weights_digest(checkpoint) != manifest[old_id]["weights"]


def test_two_weights_under_one_name_never_mix_in_one_row(tiny_run, tmp_path):
    out, checkpoint = tiny_copy(tiny_run, tmp_path)
    path = out / RECORDS_FILE
    header, *rows = path.read_text().splitlines(keepends=True)
    tiny_rows = [row for row in rows if row.startswith("tiny,")]
    path.write_text(header + "".join(row for row in rows if row not in tiny_rows[-3:]))  # interrupted: 3 missing
    retrain(checkpoint, seed=2)
    assert [s.episodes for s in run(out, [CheckpointAgent(checkpoint, "tiny")])] == [8]  # all 8, not the 3
    records = read_records(path)
    with pytest.raises(ValueError, match="several agents under one name"):
        comparison_table(records, ["expert-aware", "tiny"], [0.5], [3])
    with pytest.warns(UserWarning, match="leaving out the records of earlier agents"):
        write_report(records, out, ["expert-aware", "tiny"], levels=[0.5], joints=[3])
    new_id = records["agent_id"].iloc[-1]
    cells = pd.read_csv(out / "cells.csv").query("model == 'tiny'")
    assert set(cells["agent_id"]) == {new_id} and cells[cells["task"].isna()]["episodes"].tolist() == [4, 4]
    assert f"tiny = {new_id}" in (out / "tables" / "comparison.md").read_text()


def test_a_checkpoint_resaved_after_it_was_chosen_fails_to_load(tmp_path):
    agent = CheckpointAgent(tiny_checkpoint(tmp_path / "tiny"), "tiny")
    retrain(agent.checkpoint, seed=3)
    with pytest.raises(ValueError, match=rf"holds other weights .* than {agent.weights}"):
        agent.build(None)


def test_same_seed_same_outcomes_on_worker_processes(tiny_run, tmp_path):
    out = tmp_path / "run"
    run(out, [tiny_run[1][0]], executor="process", workers=2, per_job=1)  # other order, other processes
    expected = outcomes(tiny_run[0])
    pd.testing.assert_frame_equal(outcomes(out), expected[expected["model"] == "expert-aware"].reset_index(drop=True))


def test_submitit_local_executor_gives_the_same_records(tiny_run, tmp_path):
    pytest.importorskip("submitit")
    out = tmp_path / "run"
    run(out, [tiny_run[1][0]], executor="submitit", workers=2, submitit_cluster="local")
    expected = outcomes(tiny_run[0])
    pd.testing.assert_frame_equal(outcomes(out), expected[expected["model"] == "expert-aware"].reset_index(drop=True))
    assert list((out / "submitit").glob("*_log.out"))  # the jobs ran as submitit jobs


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed (optional)")
def test_ray_local_executor_gives_the_same_records(tiny_run, tmp_path):
    out = tmp_path / "run"
    run(out, [tiny_run[1][0]], executor="ray", workers=2)
    expected = outcomes(tiny_run[0])
    pd.testing.assert_frame_equal(outcomes(out), expected[expected["model"] == "expert-aware"].reset_index(drop=True))


def test_failure_onset_strikes_at_its_step():
    runner = EpisodeRunner(ExpertAgent(), max_episode_steps=30)
    condition = Condition.single(1, 0.7, onset_step=12)
    episode = grid_episodes([condition], tasks=[0], episodes_per_cell=1)[0]
    rollout = runner.rollout(episode)
    runner.close()
    health = rollout["next", "observation", "health"][:, 1]
    assert torch.allclose(health[:12], torch.ones(12)) and torch.allclose(health[12:], torch.full((18,), 0.3))


def _paired(refined: dict[str, list[bool]], start: dict[str, list[bool]]) -> pd.DataFrame:
    rows = [
        (model, 0, condition, episode, won)
        for model, outcomes in (("rl", refined), ("bc", start))
        for condition, wins in outcomes.items()
        for episode, won in enumerate(wins)
    ]
    return paired_differences(pd.DataFrame(rows, columns=["model", "task", "condition", "episode", "success"]), "rl", "bc")


def test_keep_or_discard_keeps_only_a_significant_gain_that_spares_the_healthy_arm():
    better = {"J5-w0.7": [True] * 8, "healthy": [True, True]}
    start = {"J5-w0.7": [False] * 8, "healthy": [True, True]}
    assert keep_or_discard(_paired(better, start)).keep
    noisy = keep_or_discard(_paired({"J5-w0.7": [True] * 3 + [False] * 5}, {"J5-w0.7": [False] * 8}))
    assert not noisy.keep and "not better at p < 0.05" in noisy.reason
    hurts_healthy = keep_or_discard(_paired({**better, "healthy": [True, False]}, start))
    assert not hurts_healthy.keep and "healthy 2 -> 1 of 2" in hurts_healthy.reason
    assert not keep_or_discard(_paired({"healthy": [True]}, {"healthy": [True]})).keep


#: The paper's Tables 1 (its baseline) and 2 (its model), as printed: success (%) at w = 0.3, 0.5, 0.7, 0.9.
PAPER_TABLE_1 = {0: [100, 100, 97.5, 100], 1: [45, 15, 0, 0], 2: [95, 97.5, 87.5, 72.5], 3: [42.5, 0, 0, 0],
                 4: [97.5] * 4, 5: [100, 95, 65, 67.5], 6: [100, 97.5, 90, 72.5]}
PAPER_TABLE_2 = {0: [91, 86, 72, 71], 1: [89, 22, 2, 0], 2: [96, 94, 85, 83], 3: [39, 34, 3, 0],
                 4: [97, 90, 95, 89], 5: [90, 86, 82, 79], 6: [71, 78, 79, 82]}


def test_the_papers_per_task_table_averages_to_its_tables_1_and_2():
    cells = paper_cells()
    assert len(cells) == 2 * 10 * 29 and set(cells["episodes"]) == {4, 10}
    rates = cells.groupby(["model", "condition"])["successes"].sum() / cells.groupby(["model", "condition"])["episodes"].sum()
    for model, table, healthy in (("baseline", PAPER_TABLE_1, 97.5), ("ours", PAPER_TABLE_2, 99.0)):
        assert 100 * rates[model, "healthy"] == pytest.approx(healthy)
        for joint, row in table.items():
            got = [100 * rates[model, Condition.single(joint, w).name] for w in (0.3, 0.5, 0.7, 0.9)]
            assert got == pytest.approx(row), (model, joint)


def test_fisher_exact_p_of_two_independent_rates():
    assert fisher_exact_p(3, 10, 9, 10) == pytest.approx(0.019766, abs=1e-5)  # the textbook 2x2 table
    assert fisher_exact_p(9, 10, 3, 10) == pytest.approx(fisher_exact_p(3, 10, 9, 10))
    assert fisher_exact_p(5, 10, 10, 20) == pytest.approx(1.0) and fisher_exact_p(0, 40, 0, 4) == 1.0
    with pytest.raises(ValueError, match="successes <= episodes"):
        fisher_exact_p(5, 4, 1, 4)


def test_beside_the_paper_counts_only_the_tasks_and_conditions_both_sides_have():
    rows = [("ours", 0, "healthy", k, True) for k in range(4)]
    rows += [("ours", 0, "J1-w0.3", k, k < 3) for k in range(4)] + [("ours", 1, "J1-w0.3", k, False) for k in range(4)]
    records = pd.DataFrame(rows, columns=["model", "task", "condition", "episode", "success"])
    table = beside_the_paper(records, "ours", "baseline").set_index("condition")
    # The paper's baseline on tasks 0 and 1 at J1 w=0.3: 25% and 0% of 4 episodes each.
    assert table.loc["J1-w0.3", ["successes", "episodes", "paper_successes", "paper_episodes"]].tolist() == [3, 8, 1, 8]
    assert table.loc["healthy", ["paper_successes", "paper_episodes"]].tolist() == [8, 8]
    assert table.loc[DEGRADED_POOL, "paper_episodes"] == 8 and list(table.index)[-1] == DEGRADED_POOL
    assert table.loc["J1-w0.3", "p_value"] == pytest.approx(fisher_exact_p(3, 8, 1, 8))
    per_task = beside_the_paper(records, "ours", "ours", by=("task", "condition")).set_index(["task", "condition"])
    assert per_task.loc[(0, "J1-w0.3"), ["paper_successes", "paper_episodes"]].tolist() == [9, 10]
    assert per_task.loc[(1, "J1-w0.3"), "beyond_noise"]  # 0 of 4 against the paper's 10 of 10
    assert "| J1-w0.3 | 37.5% (3/8) |" in beside_the_paper_markdown(table.reset_index(), "ours", "baseline")
    with pytest.raises(ValueError, match="unknown paper model"):
        beside_the_paper(records, "ours", "expert")
    with pytest.raises(ValueError, match="no records of 'base'"):
        beside_the_paper(records, "base", "baseline")
