"""HealthDistribution: what it draws, the onset labels it gives in an env, the configurations it rejects."""

import numpy as np
import pytest
from torchrl.envs import TransformedEnv

from hvla.envs import PAPER_WEAKNESS_LEVELS, DegradedArmEnv, HealthDistribution, RandomHealth
from hvla.trainers.rl import RefineConfig

DRAWS = 4000


def _within_binomial(successes: int, probability: float, trials: int = DRAWS) -> bool:
    """``successes`` lies within 4 standard deviations of a Binomial(trials, probability)."""
    return abs(successes - trials * probability) <= 4 * np.sqrt(trials * probability * (1 - probability)) + 1


def test_distribution_draws_its_shares_counts_and_weakness_range():
    distribution = HealthDistribution(
        healthy_probability=0.2,
        num_degraded=(1, 2, 3),
        num_degraded_probabilities=(0.5, 0.3, 0.2),
        weakness=(0.2, 0.95),
        continuous=True,
        joints=(1, 3, 5),
        onset_probability=0.25,
        onset_steps=(10, 20),
    )
    rng = np.random.default_rng(0)
    draws = [distribution.sample(rng) for _ in range(DRAWS)]
    health = np.array([h for h, _ in draws])
    onsets = [onset for _, onset in draws]
    healthy = (health == 1).all(1)
    assert _within_binomial(int(healthy.sum()), 0.2)
    counts = (health[~healthy] < 1).sum(1)
    for count, probability in zip((1, 2, 3), (0.5, 0.3, 0.2), strict=True):
        assert _within_binomial(int((counts == count).sum()), probability, trials=len(counts))
    assert set(np.flatnonzero((health < 1).any(0))) == {1, 3, 5}
    weakness = 1 - health[health < 1]
    assert weakness.min() >= 0.2 and weakness.max() <= 0.95
    assert np.ptp(weakness) > 0.5  # continuous, spread over the range
    assert all(onset is None for onset, is_healthy in zip(onsets, healthy, strict=True) if is_healthy)
    degraded_onsets = [onset for onset, is_healthy in zip(onsets, healthy, strict=True) if not is_healthy]
    with_onset = [onset for onset in degraded_onsets if onset is not None]
    assert _within_binomial(len(with_onset), 0.25, trials=len(degraded_onsets))
    assert set(with_onset) == set(range(10, 21))


def test_distribution_draws_the_paper_levels_by_default():
    rng = np.random.default_rng(1)
    health = np.array([HealthDistribution().sample(rng)[0] for _ in range(400)])
    assert ((health < 1).sum(1) == 1).all()
    assert set(np.round(1 - health[health < 1], 6)) == set(PAPER_WEAKNESS_LEVELS)


def test_same_seed_same_draws():
    distribution = HealthDistribution(num_degraded=(1, 2), onset_probability=0.5)

    def draws(seed: int) -> list:
        rng = np.random.default_rng(seed)
        return [(tuple(h), onset) for h, onset in (distribution.sample(rng) for _ in range(20))]

    assert draws(3) == draws(3) and draws(3) != draws(4)


def test_onset_label_is_healthy_before_the_onset_and_the_new_health_from_it_on():
    distribution = HealthDistribution(num_degraded=2, onset_probability=1.0, onset_steps=(3, 3))
    env = TransformedEnv(DegradedArmEnv(cameras=(), max_episode_steps=6), RandomHealth(distribution, seed=0))
    rollout = env.rollout(6)
    env.close()
    observed = rollout["observation", "health"]  # the frame each action is chosen from
    after = rollout["next", "observation", "health"]
    # Steps 0-2 run healthy; step 3's action runs under the new health, which frames 4 on observe.
    assert (observed[:4] == 1).all() and (after[:3] == 1).all()
    assert (after[3] < 1).sum() == 2 and (after[3:] == after[3]).all() and (observed[4:] == after[3]).all()


@pytest.mark.parametrize(
    "fields, message",
    [
        (dict(healthy_probability=1.5), "healthy_probability must lie in"),
        (dict(onset_probability=-0.1), "onset_probability must lie in"),
        (dict(num_degraded=0), "num_degraded must lie in 1..7"),
        (dict(num_degraded=(1, 3), joints=(0, 1)), "num_degraded must lie in 1..2"),
        (dict(num_degraded=(1, 2), num_degraded_probabilities=(0.5,)), "one probability in"),
        (dict(num_degraded=(1, 2), num_degraded_probabilities=(0.5, 0.6)), "must sum to 1"),
        (dict(weakness=(0.2, 1.2)), "weakness levels must lie in"),
        (dict(weakness=(0.9, 0.2), continuous=True), "low <= high"),
        (dict(weakness=(0.1, 0.2, 0.3), continuous=True), "takes \\(low, high\\)"),
        (dict(joints=(0, 7)), "joint ids in 0..6"),
        (dict(joints=(1, 1)), "distinct"),
        (dict(onset_steps=(0, 10)), "1 <= low <= high"),
        (dict(onset_steps=(20, 10)), "1 <= low <= high"),
    ],
)
def test_bad_configurations_are_rejected(fields, message):
    with pytest.raises(ValueError, match=message):
        HealthDistribution(**fields)


def test_random_health_takes_a_distribution_or_its_fields_not_both():
    assert RandomHealth(num_degraded=2).distribution == HealthDistribution(num_degraded=(2,))
    with pytest.raises(TypeError, match="not both"):
        RandomHealth(HealthDistribution(), num_degraded=2)


def test_refine_config_builds_its_distribution():
    distribution = RefineConfig(num_degraded=(1, 3), weakness=(0.3, 0.6), healthy_probability=0.2).health
    assert distribution == HealthDistribution(
        healthy_probability=0.2, num_degraded=(1, 3), weakness=(0.3, 0.6), continuous=True
    )
