"""Collection plans and the resumable collector."""

import numpy as np
import pytest

from hvla.data import EpisodeWriter, RecordingConfig, Source, read_episode_metadata
from hvla.data.collection import EpisodeSpec, collect, completed_specs, grid_plan, healthy_plan, paper_plan, random_plan
from hvla.health import health_from_weakness
from hvla.rollouts import ExpertEpisodes


def test_plan_sizes_and_contents():
    paper = paper_plan()
    assert len(paper) == 7 * 4 * 2 + 50
    assert sum(spec.metadata(Source.SCRIPTED).degraded_joint == -1 for spec in paper) == 50
    assert len(set(paper)) == len(paper)  # no episode twice
    assert len(grid_plan(3)) == 10 * 7 * 4 * 3
    assert len(healthy_plan(2)) == 20
    multi = random_plan(200, max_degraded_joints=3, seed=1, healthy_fraction=0.0)
    counts = {int((np.asarray(spec.health) < 1).sum()) for spec in multi}
    assert counts == {1, 2, 3}
    assert random_plan(20, seed=4) == random_plan(20, seed=4)


def test_spec_metadata_codes():
    assert EpisodeSpec.make(0, 0, np.ones(7)).metadata(Source.SCRIPTED).degraded_joint == -1
    single = EpisodeSpec.make(1, 60, health_from_weakness(3, 0.7)).metadata(Source.POLICY)
    assert (single.degraded_joint, round(single.weakness, 6), single.init_state_id) == (3, 0.7, 10)
    several = np.ones(7)
    several[[1, 4]] = (0.5, 0.2)
    assert EpisodeSpec.make(0, 0, several).metadata(Source.SCRIPTED).degraded_joint == -2
    with pytest.raises(ValueError, match="J2"):
        EpisodeSpec.make(0, 0, np.r_[1, 1, 2.0, 1, 1, 1, 1])


def test_collection_resumes_without_duplicates(tmp_path):
    plan = [EpisodeSpec.make(2, 0, np.ones(7)), EpisodeSpec.make(8, 1, health_from_weakness(0, 0.3))]
    config = RecordingConfig(root=tmp_path / "data", image_size=(32, 32))
    runner = ExpertEpisodes(image_size=32)
    with EpisodeWriter(config) as writer:
        first = collect(plan[:1], writer, runner, Source.SCRIPTED)
    with EpisodeWriter(config) as writer:
        second = collect(plan, writer, runner, Source.SCRIPTED)
    assert first["saved"] == 1 and second == {"saved": 1, "discarded": 0, "skipped": 1, "successful": 1}
    assert completed_specs(config.root) == set(plan)
    episodes = read_episode_metadata(config.root)
    assert episodes["task_id"].tolist() == [2, 8]
    assert episodes["degraded_joint"].tolist() == [-1, 0]
    assert episodes["success"].all()
