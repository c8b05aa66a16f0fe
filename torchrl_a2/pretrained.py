"""Checkpoints shipped inside the package: ``load_pretrained("dobnet")`` and ``("quantized")``.

Examples:
    >>> net, info = load_pretrained("dobnet")  # doctest: +SKIP
    >>> info["metrics"]["evaluation"]["regulation_error"]["mean"]  # doctest: +SKIP
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["pretrained_path", "load_pretrained", "PRETRAINED"]

PRETRAINED = {"dobnet": "dobnet.pt", "quantized": "quantized_dobnet.pt"}


def pretrained_path(name: str) -> Path:
    """Path of a shipped checkpoint."""
    if name not in PRETRAINED:
        raise ValueError(f"unknown pretrained model {name!r}; available: {sorted(PRETRAINED)}")
    path = Path(str(resources.files("torchrl_a2").joinpath("assets", PRETRAINED[name])))
    if not path.is_file():
        raise FileNotFoundError(f"shipped checkpoint {path} is missing from this installation")
    return path


def load_pretrained(name: str = "dobnet"):
    """Loads a shipped model: ``(module, checkpoint payload)``.

    ``dobnet`` gives a :class:`~torchrl_a2.modules.DOBNet`; ``quantized`` the fully quantized
    DOB-net (see :func:`torchrl_a2.graph.load_quantized`).
    """
    path = pretrained_path(name)
    if name == "dobnet":
        from torchrl_a2.modules import load_dobnet
        return load_dobnet(path)
    from torchrl_a2.quantized import load_quantized
    return load_quantized(path)
