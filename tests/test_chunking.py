"""ChunkedPolicy composed by hand: what it needs from the env."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector

from hvla.envs import DegradedArmEnv
from hvla.keys import ACTION_CHUNK_KEY
from hvla.modules import ChunkedPolicy


def _zero_chunks() -> TensorDictModule:
    return TensorDictModule(
        lambda state: torch.zeros(*state.shape[:-1], 8, 7), in_keys=[("observation", "state")], out_keys=[ACTION_CHUNK_KEY]
    )


@pytest.mark.parametrize("run", [lambda env, policy: env.rollout(2, policy), lambda env, policy: Collector(env, policy, frames_per_batch=2, total_frames=2)])
def test_without_init_tracker_the_error_says_to_add_it(run):
    env = DegradedArmEnv(cameras=(), max_episode_steps=4)
    try:
        with pytest.raises(KeyError, match=r"'is_init'.*add torchrl\.envs\.InitTracker\(\) to the env"):
            run(env, ChunkedPolicy(_zero_chunks()))
    finally:
        env.close()
