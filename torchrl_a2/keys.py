"""The TensorDict keys the package's modules write and its analysis reads, in one place.

A quantized policy writes its codes under :data:`OBSERVATION_CODE`, :data:`HIDDEN_CODE` and
:data:`ACTION_CODE`; recorded rollouts add :data:`MASK` (the valid steps) and the codes of the
state every episode starts in (:data:`INITIAL_HIDDEN_CODE`, :data:`INITIAL_ACTION_CODE`). This
module imports nothing, so every layer may use it.

Examples:
    >>> CODE_KEYS
    ('observation_code', 'hidden_code', 'action_code')
"""
from __future__ import annotations

__all__ = ["OBSERVATION_CODE", "HIDDEN_CODE", "ACTION_CODE", "CODE_KEYS", "MASK", "INITIAL_HIDDEN_CODE",
           "INITIAL_ACTION_CODE", "INITIAL_CODE_KEYS"]

OBSERVATION_CODE = "observation_code"
HIDDEN_CODE = "hidden_code"
ACTION_CODE = "action_code"
#: The three codes of a step, in the order the analysis reads them.
CODE_KEYS = (OBSERVATION_CODE, HIDDEN_CODE, ACTION_CODE)

#: The valid steps of recorded rollouts (``[E, T]`` bools).
MASK = "mask"
INITIAL_HIDDEN_CODE = "initial_hidden_code"
INITIAL_ACTION_CODE = "initial_action_code"
#: The per-episode codes of the state every recorded episode starts in.
INITIAL_CODE_KEYS = (INITIAL_HIDDEN_CODE, INITIAL_ACTION_CODE)
