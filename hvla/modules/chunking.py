"""Execution of action chunks, one action per env step: open loop (the paper runs all 8 before re-querying),
or re-planned every few steps with the overlapping chunks averaged (ACT's temporal ensembling).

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


def check_execution(execute_steps: int | None, ensemble_decay: float | None) -> None:
    """Raise ValueError for a re-planning period below 1, or ensembling without re-planning or with a negative decay."""
    if execute_steps is not None and execute_steps < 1:
        raise ValueError(f"execute_steps must be >= 1, got {execute_steps}")
    if ensemble_decay is not None:
        if ensemble_decay < 0:
            raise ValueError(f"ensemble_decay must be >= 0, got {ensemble_decay}")
        if execute_steps is None:
            raise ValueError("ensemble_decay averages overlapping chunks: set execute_steps below the chunk length")


class ChunkedPolicy(TensorDictModuleBase):
    """Wraps a chunk-predicting policy into a per-step one.

    Queries ``policy`` for rows whose episode just started (``init_key``, written by TorchRL's
    ``InitTracker``) or that have executed ``execute_steps`` actions of their chunk (default: the
    whole chunk, as the paper), and writes the next action of each row's chunk to ``action_key``.
    A shorter ``execute_steps`` re-plans more often: more closed-loop, more policy calls.
    ``step_key``, if given, receives each row's index (int64) of that action within its chunk
    (what a per-step residual on top of the chunk reads).

    ``ensemble_decay`` (m >= 0) averages instead of switching: every chunk queried in the last
    chunk-length steps proposes its action for this step, weighted by exp(-m i) with i = 0 for
    the oldest (ACT's temporal ensembling, Zhao et al. 2023: a new chunk bends the motion instead
    of replacing it; m = 0 weighs them alike). Re-planning then happens every ``execute_steps``.
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        action_key: NestedKey = ACTION_KEY,
        init_key: NestedKey = "is_init",
        execute_steps: int | None = None,
        step_key: NestedKey | None = None,
        ensemble_decay: float | None = None,
    ) -> None:
        super().__init__()
        check_execution(execute_steps, ensemble_decay)
        if ensemble_decay is not None and step_key is not None:
            raise ValueError("an ensembled action comes from several chunks: it has no step within one (step_key)")
        self.policy = policy
        self.execute_steps = execute_steps
        self.ensemble_decay = ensemble_decay
        self.chunk_key, self.action_key, self.init_key, self.step_key = chunk_key, action_key, init_key, step_key
        self.in_keys = [*policy.in_keys, init_key]
        self.out_keys = [action_key] if step_key is None else [action_key, step_key]
        self._chunk: torch.Tensor | None = None
        self._next: torch.Tensor | None = None
        # Temporal ensembling: the recent chunks [rows, slots, C, A] (rows: the batch flattened), their ages in steps (-1: none).
        self._recent: torch.Tensor | None = None
        self._ages: torch.Tensor | None = None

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
        if self.ensemble_decay is None:
            index = self._next.reshape(*batch, 1, 1).expand(*batch, 1, self._chunk.shape[-1])
            action = self._chunk.gather(len(batch), index).squeeze(len(batch))
        else:
            action = self._ensembled(replan, is_init.reshape(batch))
        tensordict.set(self.action_key, action)
        if self.step_key is not None:
            tensordict.set(self.step_key, self._next.clone())
        self._next = self._next + 1
        return tensordict

    def _ensembled(self, replan: torch.Tensor, is_init: torch.Tensor) -> torch.Tensor:
        """This step's action averaged over the recent chunks (the one just queried, where ``replan``, among them)."""
        batch = replan.shape
        chunks = self._chunk.reshape(-1, *self._chunk.shape[len(batch):])  # [rows, C, A]
        rows, chunk_length = chunks.shape[0], chunks.shape[1]
        if self._recent is None or self._recent.shape[0] != rows:
            slots = -(-chunk_length // self.execute_steps)
            self._recent = chunks.new_zeros(rows, slots, *chunks.shape[1:])
            self._ages = torch.full((rows, slots), -1, dtype=torch.long)
        self._ages[is_init.reshape(rows)] = -1  # a new episode forgets the last one's chunks
        empty = self._ages < 0
        slot = torch.where(empty.any(-1), empty.long().argmax(-1), self._ages.argmax(-1))  # an empty slot, else the oldest
        new = replan.reshape(rows).nonzero().squeeze(-1)
        self._recent[new, slot[new]] = chunks[new]
        self._ages[new, slot[new]] = 0
        live = (self._ages >= 0) & (self._ages < chunk_length)
        older = (self._ages.unsqueeze(-1) < self._ages.unsqueeze(-2)) & live.unsqueeze(-2)  # [rows, j, i]: i older than j
        weights = torch.exp(-self.ensemble_decay * older.sum(-1).float()) * live  # exp(-m i), i = 0 for the oldest
        index = self._ages.clamp(0, chunk_length - 1)[..., None, None].expand(rows, -1, 1, chunks.shape[-1])
        proposals = self._recent.gather(2, index).squeeze(2)  # [rows, slots, A]: each chunk's action for this step
        action = (weights.unsqueeze(-1) * proposals).sum(1) / weights.sum(-1, keepdim=True)
        self._ages = torch.where(self._ages >= 0, self._ages + 1, self._ages)
        return action.reshape(*batch, -1)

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
