"""Where models run and at what precision: ``--device`` / ``--precision`` flags, autocast, the CPU boundary.

Models may run on a GPU; the simulation and the datasets stay on the CPU. The boundary is
explicit: a training batch crosses once per batch (``batch.to(device)``), a policy acting in an
env crosses through :class:`OnDevice` (its inputs once, its outputs once).

- :func:`resolve_device`: ``auto`` (cuda if available, else mps, else cpu), ``cpu``, ``cuda``,
  ``cuda:<index>`` or ``mps`` -> ``torch.device``, refusing a malformed or unavailable one;
- :func:`check_device_flags`: both flags of a config, checked when it is parsed;
- :func:`check_precision` and :func:`autocast`: ``fp32``, or ``bf16`` autocast (weights,
  optimiser state and checkpoints stay fp32);
- :func:`cpu_copy`: a state (e.g. an optimiser's) with every tensor on the CPU, loadable anywhere.
"""

import contextlib
import re
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

PRECISIONS = ("fp32", "bf16")
_DEVICE_SPEC = re.compile(r"auto|cpu|mps|cuda(:\d+)?")


def resolve_device(spec: str | torch.device, flag: str = "--device") -> torch.device:
    """The device ``spec`` names; ValueError naming ``flag`` when it is malformed or not on this machine."""
    if isinstance(spec, torch.device):
        spec = str(spec)
    if not isinstance(spec, str) or not _DEVICE_SPEC.fullmatch(spec):
        raise ValueError(f"{flag} must be auto, cpu, cuda, cuda:<index> or mps, got {spec!r}")
    if spec == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        return torch.device("mps" if torch.backends.mps.is_available() else "cpu")
    device = torch.device(spec)
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"{flag} {spec}: CUDA is not available on this machine; use cpu or auto")
        if device.index is not None and device.index >= count:
            raise ValueError(f"{flag} {spec}: this machine has {count} CUDA device(s), cuda:0..cuda:{count - 1}")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"{flag} {spec}: MPS is not available on this machine; use cpu or auto")
    return device


def check_precision(precision: str, device: torch.device, flag: str = "--precision") -> None:
    """ValueError naming ``flag`` unless ``precision`` is one of ``PRECISIONS`` and runs on ``device``."""
    if precision not in PRECISIONS:
        raise ValueError(f"{flag} must be one of {list(PRECISIONS)}, got {precision!r}")
    if precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise ValueError(f"{flag} bf16: {torch.cuda.get_device_name(device)} does not support bfloat16; use fp32")


def check_device_flags(device: str, precision: str, prefix: str = "") -> torch.device:
    """Check a config's ``--<prefix>device`` and ``--<prefix>precision`` (ValueError naming the flag); returns the device."""
    resolved = resolve_device(device, f"--{prefix}device")
    check_precision(precision, resolved, f"--{prefix}precision")
    return resolved


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    """bf16 autocast on ``device``'s type for ``"bf16"``; for ``"fp32"`` a no-op (results bit-identical to none)."""
    check_precision(precision, device)
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def cpu_copy(state: Any) -> Any:
    """``state`` (nested dicts, lists and tuples) with every tensor copied to the CPU."""
    if isinstance(state, torch.Tensor):
        return state.cpu()
    if isinstance(state, dict):
        return {key: cpu_copy(value) for key, value in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(cpu_copy(value) for value in state)
    return state


class OnDevice(TensorDictModuleBase):
    """Runs a TensorDict module on ``device`` beside an env that stays where it is.

    The module's ``in_keys`` are selected and moved to ``device`` in one transfer, it runs there
    (under ``precision``'s autocast), and its ``out_keys`` come back to the input's device (the
    CPU for a TensorDict without one) in one transfer, floating-point ones as float32, the
    dtype the env and the recorded data use. The module itself is moved to ``device``.
    """

    def __init__(self, module: TensorDictModuleBase, device: str | torch.device, precision: str = "fp32") -> None:
        super().__init__()
        self.device = resolve_device(device, "device")
        check_precision(precision, self.device, "precision")
        self.module = module.to(self.device)
        self.precision = precision
        self.in_keys, self.out_keys = list(module.in_keys), list(module.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = tensordict.select(*self.in_keys, strict=False).to(self.device)
        with autocast(self.device, self.precision):
            outputs = self.module(inputs).select(*self.out_keys, strict=False)
        home = tensordict.device if tensordict.device is not None else torch.device("cpu")
        outputs = outputs.to(home).apply(lambda value: value.float() if value.is_floating_point() else value)
        return tensordict.update(outputs)
