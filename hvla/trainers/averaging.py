"""An exponential moving average (EMA) of the trained parameters: the weights a BC run ships with ``--train.ema_decay``.

Closed-loop success can differ between neighbouring checkpoints of one run whose losses hardly do;
averaging the weights over the last steps is the usual remedy in behaviour cloning. torch's
``AveragedModel`` copies the whole module, while fine-tuning trains a small part of a large frozen
network (the health projector and the head of a VLA), so this keeps one copy of the trained tensors
alone.
"""

import contextlib
from collections.abc import Iterable, Iterator
from typing import Any

import torch
from torch import nn


class ParameterEMA:
    """EMA of ``parameters`` (name -> trained parameter), updated after each optimiser step.

    The decay warms up as ``(1 + n) / (10 + n)`` after ``n`` updates until it reaches ``decay``, so
    the starting weights fade within the first steps rather than after ``1 / (1 - decay)`` of them.
    """

    def __init__(self, parameters: Iterable[tuple[str, nn.Parameter]], decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"the EMA decay must lie in (0, 1), got {decay}")
        self.decay = decay
        self.parameters = dict(parameters)
        if not self.parameters:
            raise ValueError("the EMA averages no parameter: none is trained")
        self.average = {name: parameter.detach().clone() for name, parameter in self.parameters.items()}
        self.updates = 0

    def rate(self) -> float:
        """The decay of the next update."""
        return min(self.decay, (1 + self.updates) / (10 + self.updates))

    @torch.no_grad()
    def update(self) -> None:
        """Move the average towards the parameters' current values."""
        weight = 1.0 - self.rate()
        for name, parameter in self.parameters.items():
            self.average[name].lerp_(parameter, weight)
        self.updates += 1

    @torch.no_grad()
    def copy_to_parameters(self) -> None:
        """Overwrite the parameters with their average (the model a run saves)."""
        for name, parameter in self.parameters.items():
            parameter.copy_(self.average[name])

    @contextlib.contextmanager
    def swapped_in(self) -> Iterator[None]:
        """The parameters hold their average inside the block and their trained values again after it."""
        trained = {name: parameter.detach().clone() for name, parameter in self.parameters.items()}
        self.copy_to_parameters()
        try:
            yield
        finally:
            with torch.no_grad():
                for name, parameter in self.parameters.items():
                    parameter.copy_(trained[name])

    def state_dict(self) -> dict[str, Any]:
        """The average (on the CPU) and the number of updates, for a checkpoint."""
        return {"updates": self.updates, "average": {name: value.cpu() for name, value in self.average.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (onto the parameters' devices); the averaged names must match."""
        if set(state["average"]) != set(self.average):
            raise ValueError(
                f"the checkpoint's EMA averages other parameters ({len(state['average'])} tensors vs {len(self.average)})"
            )
        self.updates = int(state["updates"])
        for name, value in state["average"].items():
            self.average[name].copy_(value)
