"""Where the work runs: one device for the env, the nets, replay storage and recorded codes.

Every entry point (``evaluate``, the training recipes, quantize, extract, ``MachinePolicy``, the
CLI's ``--device``) takes a device and resolves it here. ``cpu`` is the default and gives the same
numbers as before devices existed, bit for bit; ``auto`` picks CUDA when it is present.

Examples:
    >>> resolve_device(None)
    device(type='cpu')
    >>> resolve_device("auto") == (torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu"))
    True
    >>> resolve_device("tpu")
    Traceback (most recent call last):
    ...
    ValueError: device must be 'cpu', 'auto', 'cuda' or 'cuda:N' (or a torch.device), got 'tpu'
"""
from __future__ import annotations

import copy

import torch

__all__ = ["resolve_device", "module_device", "on_device"]


def resolve_device(device=None) -> torch.device:
    """``None``/``"cpu"`` -> CPU; ``"auto"`` -> CUDA when available, else CPU; ``"cuda[:N]"`` -> that
    GPU, refused with a message naming the option when CUDA is absent or N is out of range."""
    bad = f"device must be 'cpu', 'auto', 'cuda' or 'cuda:N' (or a torch.device), got {device!r}"
    if device is None:
        return torch.device("cpu")
    if isinstance(device, str) and device == "auto":
        return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(bad) from None
    if resolved.type not in ("cpu", "cuda"):
        raise ValueError(bad)
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r}: CUDA is not available on this machine (torch "
                             f"{torch.__version__}); use device='cpu' or 'auto'")
        if resolved.index is not None and resolved.index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return resolved


def module_device(module) -> torch.device | None:
    """The device of ``module``'s first parameter or buffer (None for a module without tensors)."""
    if not isinstance(module, torch.nn.Module):
        return None
    for tensor in module.parameters():
        return tensor.device
    for tensor in module.buffers():
        return tensor.device
    return None


def on_device(module, device: torch.device):
    """``module`` itself when it already lives on ``device`` (or holds no tensors), else a copy moved
    there: the caller's module is never moved behind its back."""
    current = module_device(module)
    if current is None or _same(current, device):
        return module
    return copy.deepcopy(module).to(device)


def _same(a: torch.device, b: torch.device) -> bool:
    """``cuda`` and ``cuda:N`` are one device when N is the current one."""
    if a.type != b.type:
        return False
    if a.type != "cuda":
        return True
    current = torch.cuda.current_device()
    return (a.index if a.index is not None else current) == (b.index if b.index is not None else current)
