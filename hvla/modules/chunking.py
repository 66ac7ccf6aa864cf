"""Open-loop execution of action chunks, one action per env step (the paper runs all 8 before re-querying).

TorchRL's ``MultiStepActorWrapper`` does this with the cache in the TensorDict, but in torchrl
0.14.1 it breaks on ``batch_size=[]`` envs (its re-plan mask adds a batch dimension).
``ChunkedPolicy`` keeps the cache in the module instead: use one per env (or batched env)
stream, in the process that steps it.
"""

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from hvla.keys import ACTION_CHUNK_KEY, ACTION_KEY


class ChunkedPolicy(TensorDictModuleBase):
    """Wraps a chunk-predicting policy into a per-step one.

    Queries ``policy`` for rows whose episode just started (``init_key``, written by TorchRL's
    ``InitTracker``) or that have executed ``execute_steps`` actions of their chunk (default: the
    whole chunk, as the paper), and writes the next action of each row's chunk to ``action_key``.
    A shorter ``execute_steps`` re-plans more often: more closed-loop, more policy calls.
    ``step_key``, if given, receives each row's index (int64) of that action within its chunk
    (what a per-step residual on top of the chunk reads).
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        action_key: NestedKey = ACTION_KEY,
        init_key: NestedKey = "is_init",
        execute_steps: int | None = None,
        step_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        if execute_steps is not None and execute_steps < 1:
            raise ValueError(f"execute_steps must be >= 1, got {execute_steps}")
        self.policy = policy
        self.execute_steps = execute_steps
        self.chunk_key, self.action_key, self.init_key, self.step_key = chunk_key, action_key, init_key, step_key
        self.in_keys = [*policy.in_keys, init_key]
        self.out_keys = [action_key] if step_key is None else [action_key, step_key]
        self._chunk: torch.Tensor | None = None
        self._next: torch.Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        is_init = tensordict.get(self.init_key, None)
        if is_init is None:
            raise KeyError(
                f"ChunkedPolicy needs {self.init_key!r} in its input to know where episodes start (nothing else "
                "marks a reset): add torchrl.envs.InitTracker() to the env, e.g. TransformedEnv(env, InitTracker())"
            )
        replan = is_init.reshape(batch)
        if self._chunk is None or self._chunk.shape[: len(batch)] != batch:
            replan = torch.ones(batch, dtype=torch.bool)
        else:
            replan = replan | (self._next >= self._steps_per_chunk())
        if replan.any():
            chunk = self._query(tensordict, replan)
            if self.execute_steps is not None and self.execute_steps > chunk.shape[len(batch)]:
                raise ValueError(f"execute_steps {self.execute_steps} exceeds the policy's chunk of {chunk.shape[len(batch)]}")
            if self._chunk is None or self._chunk.shape != chunk.shape:
                self._chunk, self._next = chunk.clone(), torch.zeros(batch, dtype=torch.long)
            else:
                self._chunk[replan] = chunk[replan] if batch else chunk
                self._next[replan] = 0
        index = self._next.reshape(*batch, 1, 1).expand(*batch, 1, self._chunk.shape[-1])
        tensordict.set(self.action_key, self._chunk.gather(len(batch), index).squeeze(len(batch)))
        if self.step_key is not None:
            tensordict.set(self.step_key, self._next.clone())
        self._next = self._next + 1
        return tensordict

    def _steps_per_chunk(self) -> int:
        return self.execute_steps or self._chunk.shape[self._next.dim()]

    @torch.no_grad()
    def _query(self, tensordict: TensorDictBase, replan: torch.Tensor) -> torch.Tensor:
        inputs = tensordict.select(*self.policy.in_keys, strict=False)
        if not tensordict.batch_size or replan.all():
            return self.policy(inputs).get(self.chunk_key)
        chunk = torch.zeros_like(self._chunk)
        chunk[replan] = self.policy(inputs[replan]).get(self.chunk_key)
        return chunk
