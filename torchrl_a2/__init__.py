"""torchrl_a2: explain recurrent RL control policies by extracting their cyclic switchings (A²).

The main pieces are importable from the top level (loaded on first use, so ``import torchrl_a2``
stays light):

    >>> from torchrl_a2 import DisturbedPlatformEnv, DOBNet, insert_quantizers, MooreMachine, minimize
    >>> from torchrl_a2 import KeyMooreMachine, evaluate, load_pretrained
    >>> from torchrl_a2 import A2Error, errors  # every error the package raises on purpose

Importing it registers the gymnasium twin ``torchrl_a2/DisturbedPlatform-v0`` (200 steps an episode).
"""
from __future__ import annotations

from torchrl_a2._lazy import lazy_exports

__version__ = "0.1.0"  # the one source of the version (pyproject reads it)

#: Top-level name -> the module that defines it.
_EXPORTS = {
    "DisturbedPlatformEnv": "torchrl_a2.envs", "PlatformConfig": "torchrl_a2.envs",
    "DisturbedPlatformGymEnv": "torchrl_a2.envs",
    "DOBNet": "torchrl_a2.modules", "DOBNetConfig": "torchrl_a2.modules",
    "QBN": "torchrl_a2.modules", "BalancedTernaryQuantizer": "torchrl_a2.modules",
    "insert_quantizers": "torchrl_a2.modules.graph",
    "QuantizedDOBNet": "torchrl_a2.modules.quantized", "load_quantized": "torchrl_a2.modules.quantized",
    "save_quantized": "torchrl_a2.modules.quantized",
    "MooreMachine": "torchrl_a2.analysis", "ReducedMooreMachine": "torchrl_a2.analysis",
    "KeyMooreMachine": "torchrl_a2.analysis", "minimize": "torchrl_a2.analysis",
    "record_codes": "torchrl_a2.explain.recording", "MachinePolicy": "torchrl_a2.explain.machine_policy",
    "MachinePolicyKeys": "torchrl_a2.explain.machine_policy",
    "evaluate": "torchrl_a2.evaluation",
    "load_pretrained": "torchrl_a2.core.pretrained",
    "DisturbanceObserverPD": "torchrl_a2.controllers", "SaturatedPD": "torchrl_a2.controllers",
    "HybridController": "torchrl_a2.controllers", "fit_hybrid": "torchrl_a2.explain.fitted_hybrid",
    "HybridConfig": "torchrl_a2.explain.fitted_hybrid",
    "AxisMooreNet": "torchrl_a2.modules", "AxisMooreNetConfig": "torchrl_a2.modules",
    "imitate_axis_machine": "torchrl_a2.training",
    "A2Error": "torchrl_a2.errors",
}

__all__ = ["__version__", "errors", *_EXPORTS]

# The package's error types (one hierarchy under ``A2Error``): a module that imports nothing.
from torchrl_a2 import errors  # noqa: E402

# The gymnasium twin, registered on import (``gym.make("torchrl_a2:torchrl_a2/DisturbedPlatform-v0")``
# works from a process that never imported the package): a string entry point, so no torch is loaded.
from torchrl_a2.envs.registration import register_gymnasium as _register_gymnasium  # noqa: E402

_register_gymnasium()


__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
