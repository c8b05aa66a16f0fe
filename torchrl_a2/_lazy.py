"""Names a module exports lazily (PEP 562): imported from the module that defines them on first use.

A package keeps ``import torchrl_a2`` light this way, and a lower layer can offer a name defined in a
layer above it without importing upward at import time.

Examples:
    >>> namespace = {"__name__": "demo"}
    >>> getattr_, dir_ = lazy_exports(namespace, {"sqrt": "math"})
    >>> getattr_("sqrt")(9.0), "sqrt" in dir_()
    (3.0, True)
"""
from __future__ import annotations

import importlib

__all__ = ["lazy_exports"]


def lazy_exports(namespace: dict, table: dict[str, str]):
    """``(__getattr__, __dir__)`` for the module whose globals are ``namespace``: a name of ``table``
    (name -> the module defining it) is imported on first use and then cached in ``namespace``."""
    module_name = namespace["__name__"]

    def __getattr__(name: str):
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {module_name!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__():
        return sorted(set(namespace) | set(table))
    return __getattr__, __dir__
