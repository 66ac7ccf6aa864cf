"""Why a policy fails: play episodes and name where each one's target object ended.

    python recipes/failure_modes.py --agent checkpoints/base --episodes 4          # healthy, every task
    python recipes/failure_modes.py --agent checkpoints/libero_base --env.name libero --env.fast_render true \\
        --tasks "[0, 1, 4, 6, 7]" --episodes 4 --first_init_state 33 --out outputs/failure_modes/libero_base.csv
    python recipes/failure_modes.py --agent expert --joints "[1, 3]"              # the expert on degraded arms
    python recipes/failure_modes.py --agent checkpoints/libero_base --env.name libero --env.fast_render true \
        --oracle_release_radius 0.025                                             # had it opened over the plate
    python recipes/failure_modes.py --help                                        # every setting (hvla/configs/failure_modes.py)

Each episode is played as evaluation plays it (the same seeds, init states and health as
``recipes/evaluate.py``), with ``PrivilegedState`` reading the target object and its support at
every step; ``hvla.evaluation.outcomes`` names the outcome (success, knocked down, never lifted, lost, held over
the support, held elsewhere, left on the support). ``--oracle_release_radius`` plays them with the
gripper opened once the object is low over its support (``OracleRelease``): how many failures an
earlier release would turn into successes. One process; prints the counts per task and writes one
row per episode to ``--out``.
"""

from dataclasses import asdict

import pandas as pd

import hvla  # noqa: F401  (headless rendering)
from hvla.configs import parse_config
from hvla.configs.failure_modes import FailureModesConfig
from hvla.evaluation import EpisodeRunner, grid_episodes
from hvla.evaluation.agents import ExpertAgent, parse_checkpoint
from hvla.evaluation.outcomes import OUTCOMES, episode_outcome


def main(config: FailureModesConfig) -> None:
    agent = ExpertAgent(True) if config.agent == "expert" else parse_checkpoint(config.agent)
    episodes = grid_episodes(config.conditions(), config.tasks, config.episodes, config.seed, config.first_init_state)
    runner = EpisodeRunner(agent, config.max_episode_steps, config.env, observers=config.observers)
    rows = []
    try:
        for episode in episodes:
            outcome = episode_outcome(runner.rollout(episode))
            rows.append({"task": episode.task_id, "condition": episode.condition.name, "init_state": episode.init_state_id,
                         "seed": episode.seed, **asdict(outcome)})
            print(f"task {episode.task_id} {episode.condition.name} init state {episode.init_state_id}: {outcome.outcome}", flush=True)
    finally:
        runner.close()
    table = pd.DataFrame(rows)
    config.out.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(config.out, index=False)
    counts = pd.crosstab(table["task"], pd.Categorical(table["outcome"], categories=OUTCOMES), colnames=["outcome"], dropna=False)
    print(f"\n{agent.describe()}: outcomes per task ({len(table)} episodes; rows in {config.out})")
    print(counts.to_string())


if __name__ == "__main__":
    main(parse_config(FailureModesConfig))
