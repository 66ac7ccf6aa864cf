"""ChunkedPolicy composed by hand: what it needs from the env."""

import pytest
import torch
from tensordict import TensorDict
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


class _ClockChunks(torch.nn.Module):
    """Chunks that say when they were queried: step i of the chunk queried at env step q is 100 q + i."""

    def __init__(self) -> None:
        super().__init__()
        self.queries = 0

    def forward(self, clock: torch.Tensor) -> torch.Tensor:
        self.queries += 1
        chunk = 100 * clock[..., :1, None] + torch.arange(8.0)[:, None]  # [..., 8, 1]
        return chunk.expand(*clock.shape[:-1], 8, 7)


def _ensembled(execute_steps: int, decay: float) -> tuple[ChunkedPolicy, _ClockChunks]:
    clock = _ClockChunks()
    module = TensorDictModule(clock, in_keys=["clock"], out_keys=[ACTION_CHUNK_KEY])
    return ChunkedPolicy(module, execute_steps=execute_steps, ensemble_decay=decay), clock


def _play(policy: ChunkedPolicy, steps: int, resets: tuple[int, ...] = (), rows: int | None = None) -> list[torch.Tensor]:
    shape = () if rows is None else (rows,)
    actions = []
    for t in range(steps):
        is_init = torch.full((*shape, 1), t == 0 or t in resets)
        td = TensorDict(clock=torch.full((*shape, 1), float(t)), is_init=is_init, batch_size=shape)
        actions.append(policy(td)["action"])
    return actions


@pytest.mark.parametrize(("execute_steps", "decay"), [(1, 0.0), (1, 0.5), (3, 0.1)])
def test_temporal_ensembling_weighs_every_live_chunk_oldest_first(execute_steps, decay):
    policy, clock = _ensembled(execute_steps, decay)
    actions = _play(policy, 20)
    assert clock.queries == -(-20 // execute_steps)
    for t, action in enumerate(actions):
        queried = [q for q in range(0, t + 1, execute_steps) if t - q < 8]  # chunks that cover step t, oldest first
        weights = torch.exp(-decay * torch.arange(len(queried), dtype=torch.float))
        proposals = torch.tensor([100.0 * q + (t - q) for q in queried])
        expected = (weights * proposals).sum() / weights.sum()
        torch.testing.assert_close(action, expected.expand(7))


def test_temporal_ensembling_forgets_the_last_episode_row_by_row():
    policy, _ = _ensembled(1, 0.0)
    batched = _play(policy, 6, rows=3)
    policy, _ = _ensembled(1, 0.0)
    unbatched = _play(policy, 10, resets=(6,))
    torch.testing.assert_close(unbatched[6], torch.full((7,), 600.0))  # only the new episode's first chunk
    for t in range(6):
        torch.testing.assert_close(batched[t], unbatched[t].expand(3, 7))


def test_temporal_ensembling_needs_re_planning_and_no_step_index():
    chunks = _zero_chunks()
    with pytest.raises(ValueError, match="set execute_steps"):
        ChunkedPolicy(chunks, ensemble_decay=0.1)
    with pytest.raises(ValueError, match="must be >= 0"):
        ChunkedPolicy(chunks, execute_steps=1, ensemble_decay=-1.0)
    with pytest.raises(ValueError, match="step_key"):
        ChunkedPolicy(chunks, execute_steps=1, ensemble_decay=0.1, step_key="chunk_step")
