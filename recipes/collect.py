"""Record episodes of the degraded arm into a local LeRobot v3 dataset.

    python recipes/collect.py                                  # the paper's plan with the expert
    python recipes/collect.py --plan grid --episodes_per_cell 20 --recording.root outputs/data/grid
    python recipes/collect.py --plan random --episodes 2000 --health.num_degraded "[1, 2, 3]" --health.onset_probability 0.3
    python recipes/collect.py --plan healthy --episodes_per_task 30 --recording.keep_only_successful true
    python recipes/collect.py --plan healthy --episodes_per_task 30 --execution_noise 0.3   # DART noise, expert labels
    python recipes/collect.py --policy checkpoints/base --plan healthy   # source = policy
    python recipes/collect.py --policy checkpoints/base --expert_labels true --plan healthy   # DAgger: the expert labels
    python recipes/collect.py --env.name libero --plan healthy --recording.root outputs/data/libero_healthy   # LIBERO-Spatial
    python recipes/collect.py --help                           # every setting (hvla/configs/collect.py)

Plans (``--plan``, see hvla/data/collection.py) start only from the training init states. Re-running
the same command resumes: episodes already in ``<root>/collection_log.jsonl`` are skipped. Ctrl-C
or ``kill`` leaves a dataset that opens.
"""

import signal
import sys
import time

import hvla  # noqa: F401  (headless rendering)
from hvla.agents.episodes import ExpertEpisodes, ExpertLabelledEpisodes, PolicyEpisodes
from hvla.configs import parse_config
from hvla.configs.collect import CollectConfig
from hvla.data import EpisodeWriter, Source
from hvla.data.collection import collect


def main(config: CollectConfig) -> None:
    # A `kill` (SIGTERM) unwinds like Ctrl-C, so the writer still finalizes the dataset.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    image_size = config.recording.image_size[0]
    if config.expert_labels:
        factory = ExpertLabelledEpisodes(config.policy, config.expert_share, not config.health_blind, image_size, config.env,
                                         config.device, config.precision)
        source = Source.EXPERT_LABELLED
    elif config.policy is not None:
        factory, source = PolicyEpisodes(config.policy, image_size, config.env, config.device, config.precision), Source.POLICY
    else:
        factory, source = ExpertEpisodes(not config.health_blind, image_size, backend=config.env), Source.SCRIPTED
    plan = config.build_plan()
    start = time.perf_counter()
    with EpisodeWriter(config.recording) as writer:
        counts = collect(plan, writer, factory, source, config.workers)
        total = writer.num_episodes
    elapsed = time.perf_counter() - start
    played = counts["saved"] + counts["discarded"]
    print(f"{config.plan} plan: {played} episodes played ({counts['successful']} successful), {counts['saved']} saved, "
          f"{counts['discarded']} discarded, {counts['skipped']} already done; {total} episodes in {config.recording.root}")
    if played:
        print(f"{played / elapsed:.2f} episodes/s ({elapsed:.0f} s, {config.workers} worker(s))")


if __name__ == "__main__":
    main(parse_config(CollectConfig))
