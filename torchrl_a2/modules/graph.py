"""Policy-graph transforms: insert the quantizers OQ / AQ / HQ into a TorchRL policy, and strip them.

A policy here is a ``TensorDictSequential`` tree (``ProbabilisticActor`` and nested sequences
included) whose leaves are TensorDict modules. :func:`insert_quantizers` returns a NEW tree: the
containers on the way to a change are rebuilt (mutating ``.module`` in place leaves ``out_keys``
and the probabilistic part stale, measured with torchrl 0.14), every other module is the same object, so
all parameters are shared with the original policy. The result plugs into collectors, ``env.rollout``
and ``A2CLoss`` unchanged.

Insertion points:

- ``observation`` (OQ): before the first module reading ``observation_key``. The key is an env
  input, so the reconstruction goes to ``<key>_quantized`` and the modules reading the key are
  re-keyed (shallow copies sharing parameters): the stored rollout keeps the raw observation,
  and a loss recomputing the policy on it quantizes once, as the rollout did.
- ``action`` (AQ): right after the (last) module writing the deterministic action, in place. The
  start key is ``action_key`` if given, else the ``loc`` input of the distribution of a
  probabilistic policy, else ``action``; from there the search follows parameter-free pass-through
  modules back (the DOB-net's ``action_mean -> loc`` mapper and ``action_mean -> action`` copy), so
  on the DOB-net the actor and the deterministic policy both quantize ``action_mean``.
- ``hidden`` (HQ): the RNN module (torchrl ``GRUModule`` / ``LSTMModule``) is replaced by a
  :class:`~torchrl_a2.modules.quantization.QuantizedRNNModule` owning it, so the quantized state is
  what the next step receives and what the heads read, in sequential and in recurrent mode.

Accepted policy shapes: a (possibly nested, possibly probabilistic) ``TensorDictSequential`` of
``TensorDictModule`` leaves, with at most one RNN module to quantize (or ``hidden_key`` naming it),
e.g. ``Seq(input, GRUModule, head)`` or ``ProbabilisticActor(Seq(GRUModule, head, mapper))``.
``ActorValueOperator`` and other custom containers are refused with a ``ValueError`` (quantize
``avo.get_policy_operator()`` and pass ``critic=avo.get_value_operator()``: the shared trunk is
rewired in both).
"""
from __future__ import annotations

import collections
import copy
from typing import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import GRUModule, LSTMModule, ProbabilisticActor
from torchrl.modules.tensordict_module.probabilistic import SafeProbabilisticTensorDictSequential
from torchrl.modules.tensordict_module.sequence import SafeSequential

from torchrl_a2.modules.quantization import DEFAULT_CODE_KEYS, QuantizedRNNModule, Quantizer, QuantizerModule

__all__ = ["insert_quantizers", "strip_quantizers", "find_quantizers", "policy_keys"]

_RNN_TYPES = (GRUModule, LSTMModule)
# Containers rebuilt exactly (their constructors are known); other subclasses may carry state we'd lose.
_CONTAINERS = (TensorDictSequential, SafeSequential, ProbabilisticTensorDictSequential,
               SafeProbabilisticTensorDictSequential)
# Attribute marking a re-keyed shallow copy: {new key: original key}, so strip_quantizers can undo it.
_RENAMED = "_a2_renamed_in_keys"


# --- walking and rebuilding a policy tree ------------------------------------------------------
def _is_container(module) -> bool:
    return isinstance(module, TensorDictSequential)


def _children(container: TensorDictSequential) -> list[nn.Module]:
    mods = container.module
    return list(mods.values()) if isinstance(mods, nn.ModuleDict) else list(mods)


def _leaves(root) -> list[TensorDictModuleBase]:
    """Leaves in execution order."""
    if not _is_container(root):
        return [root]
    return [leaf for child in _children(root) for leaf in _leaves(child)]


def policy_keys(policy) -> list[NestedKey]:
    """Every key read or written by a module of ``policy`` (for error messages and inspection)."""
    keys: list[NestedKey] = []
    for leaf in _leaves(policy):
        for key in list(leaf.in_keys) + list(leaf.out_keys):
            if key not in keys:
                keys.append(key)
    return keys


def _check_supported(root) -> None:
    if not _is_container(root):
        raise ValueError(f"expected a TensorDictSequential policy (or ProbabilisticActor), got {type(root).__name__}")
    stack = [root]
    while stack:
        node = stack.pop()
        if _is_container(node):
            if type(node) not in _CONTAINERS and not isinstance(node, ProbabilisticActor):
                raise ValueError(f"unsupported policy container {type(node).__name__}: rebuild it from plain "
                                 "TensorDictSequential / ProbabilisticActor parts (for an ActorValueOperator: "
                                 "its get_policy_operator() with critic=get_value_operator())")
            stack.extend(_children(node))


def _new_like(container: TensorDictSequential, children: list[nn.Module]) -> TensorDictSequential:
    """A container of ``container``'s class and options over ``children`` (computes keys afresh)."""
    if isinstance(container.module, nn.ModuleDict):
        names, used = [], set()
        old = {id(m): name for name, m in container.module.items()}
        for child in children:
            name = old.get(id(child)) or getattr(child, "_a2_name", type(child).__name__.lower())
            base, i = name, 1
            while name in used:
                name, i = f"{base}_{i}", i + 1
            used.add(name)
            names.append(name)
        children = [collections.OrderedDict(zip(names, children))]
    cls = type(container)
    new = cls.__new__(cls)
    if isinstance(container, SafeProbabilisticTensorDictSequential):
        # ProbabilisticActor included: its __init__ only builds the final probabilistic module, which
        # is reused here as is (same distribution class, kwargs, log-prob settings and spec).
        SafeProbabilisticTensorDictSequential.__init__(new, *children, partial_tolerant=container.partial_tolerant)
    elif isinstance(container, ProbabilisticTensorDictSequential):
        ProbabilisticTensorDictSequential.__init__(new, *children, partial_tolerant=container.partial_tolerant,
                                                   return_composite=container.return_composite,
                                                   inplace=container.inplace)
    elif isinstance(container, SafeSequential):
        SafeSequential.__init__(new, *children, partial_tolerant=container.partial_tolerant,
                                inplace=container.inplace)
    else:
        selected = list(container.out_keys) if container._select_before_return else None
        TensorDictSequential.__init__(new, *children, partial_tolerant=container.partial_tolerant,
                                      selected_out_keys=selected, inplace=container.inplace)
    return new


def _rebuild(node, fn: Callable[[TensorDictModuleBase], list]):
    """Applies ``fn(leaf) -> replacement list`` to every leaf; rebuilds only containers that changed."""
    if not _is_container(node):
        return fn(node)
    old = _children(node)
    new = [m for child in old for m in _rebuild(child, fn)]
    if len(new) == len(old) and all(a is b for a, b in zip(new, old)):
        return [node]
    if not new:
        return []
    return [_new_like(node, new)]


def _rebuild_root(root, fn):
    out = _rebuild(root, fn)
    return out[0]


def _shallow_copy(module: nn.Module) -> nn.Module:
    """A new module object sharing parameters, buffers and submodules (own registries and keys)."""
    new = copy.copy(module)
    for name, value in vars(module).items():
        if isinstance(value, (dict, list, set)) and (name.startswith("_") or name in ("in_keys", "out_keys")):
            new.__dict__[name] = copy.copy(value)
    return new


def _rename_in_key(leaf, old: NestedKey, new: NestedKey):
    """A copy of ``leaf`` reading ``new`` where it read ``old`` (parameters shared)."""
    if isinstance(leaf, QuantizedRNNModule):
        return QuantizedRNNModule(_rename_in_key(leaf.rnn, old, new), leaf.hq, leaf.code_key)
    if isinstance(leaf, ProbabilisticTensorDictModule) or not isinstance(leaf, (TensorDictModule, *_RNN_TYPES)):
        raise ValueError(f"cannot re-key {type(leaf).__name__} reading {old!r}: unsupported module type")
    copied = _shallow_copy(leaf)
    copied.in_keys = [new if k == old else k for k in leaf.in_keys]
    renamed = dict(getattr(leaf, _RENAMED, {}))
    renamed[new] = renamed.pop(old, old)
    copied.__dict__[_RENAMED] = renamed
    return copied


def _restore_in_keys(leaf):
    renamed = leaf.__dict__.get(_RENAMED)
    if not renamed:
        return leaf
    copied = _shallow_copy(leaf)
    copied.in_keys = [renamed.get(k, k) for k in leaf.in_keys]
    del copied.__dict__[_RENAMED]
    return copied


def _missing(what: str, key, root) -> ValueError:
    return ValueError(f"{what} {key!r} not found in the policy; its keys are {policy_keys(root)}")


# --- the three insertions ---------------------------------------------------------------------
def _check_role(qbn, expected: str) -> None:
    if not isinstance(qbn, Quantizer):
        raise ValueError(f"the {expected} quantizer must be a Quantizer (QBN or BalancedTernaryQuantizer), got "
                         f"{type(qbn).__name__}")
    if qbn.role not in (expected, "generic"):
        raise ValueError(f"a quantizer with role {qbn.role!r} was passed as the {expected} quantizer")


def _check_not_quantized(root, code_key) -> None:
    if any(code_key in leaf.out_keys for leaf in _leaves(root)):
        raise ValueError(f"the policy already writes {code_key!r}: strip its quantizers first")


def _quantized_key(key: NestedKey) -> NestedKey:
    return f"{key}_quantized" if isinstance(key, str) else (*key[:-1], f"{key[-1]}_quantized")


def _first_linear(module) -> nn.Linear | None:
    if isinstance(module, nn.Linear):
        return module
    if isinstance(module, nn.Sequential) and len(module):
        return _first_linear(module[0])
    return None


def _last_linear(module) -> nn.Linear | None:
    if isinstance(module, nn.Linear):
        return module
    if isinstance(module, nn.Sequential) and len(module):
        return _last_linear(module[-1])
    return None


def _static_width(leaf, key) -> int | None:
    """The width a leaf expects for input ``key`` when its structure tells: an RNN's input, a Linear
    (or a Sequential / torchrl MLP starting with one) reading only ``key``, or a module declaring
    ``in_widths`` (one width per in_key, as the DOB-net's input module does)."""
    if isinstance(leaf, QuantizedRNNModule):
        leaf = leaf.rnn
    if isinstance(leaf, _RNN_TYPES) and leaf.in_keys[0] == key:
        return QuantizedRNNModule._net(leaf).input_size
    if not isinstance(leaf, TensorDictModule) or key not in leaf.in_keys:
        return None
    declared = getattr(leaf.module, "in_widths", None)
    if declared is not None:
        return int(declared[list(leaf.in_keys).index(key)])
    linear = _first_linear(leaf.module)
    if linear is not None and list(leaf.in_keys) == [key]:
        return linear.in_features
    return None


def _static_out_width(leaf, key) -> int | None:
    """The width a leaf writes for ``key`` when its structure tells: a Linear (or a Sequential /
    torchrl MLP ending with one) writing only ``key``, or a module declaring ``out_features``."""
    if not isinstance(leaf, TensorDictModule) or list(leaf.out_keys) != [key]:
        return None
    declared = getattr(leaf.module, "out_features", None)
    if isinstance(declared, int):
        return declared
    linear = _last_linear(leaf.module)
    return None if linear is None else linear.out_features


def _apply(root, replacements: dict):
    """Rebuilds ``root`` with each leaf ``l`` replaced by ``replacements[id(l)]`` (a module list)."""
    return _rebuild_root(root, lambda leaf: replacements.get(id(leaf), [leaf]))


def _insert_on_key(root, key: NestedKey, quantizer: Quantizer, code_key: NestedKey):
    """Inserts ``quantizer`` on ``key``: after its last writer (in place) or before its first reader.

    Returns ``(new_root, replacements)`` with ``replacements = {id(old leaf): [new modules]}``.
    """
    leaves = _leaves(root)
    writers = [leaf for leaf in leaves if key in leaf.out_keys]
    readers = [leaf for leaf in leaves if key in leaf.in_keys]
    if writers:
        anchor = writers[-1]
        if isinstance(anchor, ProbabilisticTensorDictModule):
            raise ValueError(f"{key!r} is sampled by the distribution module; quantize its deterministic "
                             f"input instead (e.g. action_key='loc'); the policy's keys are {policy_keys(root)}")
        width = _static_out_width(anchor, key)
        if width is not None and width != quantizer.in_features:
            raise ValueError(f"{quantizer.role} quantizer has in_features={quantizer.in_features} but "
                             f"{type(anchor).__name__} writes {key!r} with width {width}")
        replacements = {id(anchor): [anchor, QuantizerModule(quantizer, key, None, code_key)]}
        return _apply(root, replacements), replacements
    if not readers:
        raise _missing("insertion key", key, root)
    first = readers[0]
    width = _static_width(first, key)
    if width is not None and width != quantizer.in_features:
        raise ValueError(f"{quantizer.role} quantizer has in_features={quantizer.in_features} but "
                         f"{type(first).__name__} reads {key!r} with width {width}")
    module = QuantizerModule(quantizer, key, _quantized_key(key), code_key)
    replacements = {id(leaf): [_rename_in_key(leaf, key, module.out_keys[0])] for leaf in readers}
    replacements[id(first)].insert(0, module)
    return _apply(root, replacements), replacements


def _is_pass_through(leaf, position: int, width: int) -> bool:
    """True when ``leaf`` copies its input ``position`` unchanged to its output ``position``."""
    if type(leaf) not in (TensorDictModule,) or len(leaf.in_keys) != len(leaf.out_keys) or leaf._kwargs:
        return False
    if isinstance(leaf.module, nn.Module) and any(True for _ in leaf.module.parameters()):
        return False
    # Probe with random inputs of the quantizer's width: a renaming lambda returns them untouched.
    probes = [torch.randn(2, width, generator=torch.Generator().manual_seed(i)) for i in range(len(leaf.in_keys))]
    try:
        with torch.no_grad():
            out = leaf.module(*probes)
    except Exception:  # noqa: BLE001 - any failure means "not a plain pass-through"
        return False
    out = out if isinstance(out, tuple) else (out,)
    return len(out) == len(probes) and isinstance(out[position], torch.Tensor) and \
        out[position].shape == probes[position].shape and torch.equal(out[position], probes[position])


def _deterministic_action_key(root, action_key: NestedKey | None, width: int) -> NestedKey:
    if action_key is not None:
        return action_key
    leaves = _leaves(root)
    dist = [leaf for leaf in leaves if isinstance(leaf, ProbabilisticTensorDictModule)]
    if dist:
        dist_keys, in_keys = list(dist[-1].dist_keys), list(dist[-1].in_keys)
        if "loc" not in dist_keys:
            raise ValueError(f"the distribution reads {dict(zip(dist_keys, in_keys))} and has no 'loc': pass "
                             f"action_key= (the policy's keys are {policy_keys(root)})")
        key = in_keys[dist_keys.index("loc")]
    else:
        key = "action"
    # Follow parameter-free pass-throughs back to the module computing the action.
    for _ in range(len(leaves)):
        writers = [leaf for leaf in leaves if key in leaf.out_keys]
        if not writers:
            break
        pos = list(writers[-1].out_keys).index(key)
        if not _is_pass_through(writers[-1], pos, width):
            break
        key = writers[-1].in_keys[pos]
    return key


def _rnn_leaves(root, hidden_key):
    rnns = [leaf for leaf in _leaves(root) if isinstance(leaf, (*_RNN_TYPES, QuantizedRNNModule))]
    if hidden_key is not None:
        rnns = [leaf for leaf in rnns if hidden_key in (leaf.in_keys[1], leaf.out_keys[1])]
    return rnns


def _insert_hidden(root, hq, hidden_key, code_key):
    rnns = _rnn_leaves(root, hidden_key)
    if not rnns:
        what = "GRUModule or LSTMModule" + (f" with hidden key {hidden_key!r}" if hidden_key is not None else "")
        raise ValueError(f"cannot insert the hidden quantizer: the policy has no {what} (its keys are "
                         f"{policy_keys(root)}); see torchrl_a2.modules.graph for the accepted shapes")
    if len(rnns) > 1:
        raise ValueError(f"the policy has {len(rnns)} RNN modules (hidden keys "
                         f"{[leaf.in_keys[1] for leaf in rnns]}): pass hidden_key= to pick one")
    rnn = rnns[0]
    if isinstance(rnn, QuantizedRNNModule):
        raise ValueError(f"the RNN writing {rnn.out_keys[1]!r} is already quantized: strip its quantizers first")
    replacements = {id(rnn): [QuantizedRNNModule(rnn, hq, code_key)]}
    return _apply(root, replacements), replacements


def _insert_all(policy, quantizers: dict, keys: dict, codes: dict):
    """Inserts the quantizers given (``quantizers[role]`` not None) one role after the other, each
    on ``keys[role]`` and writing ``codes[role]``.

    Returns ``(new_root, moved)`` with ``moved = {id(original leaf): [the modules it became]}``,
    composed over the insertions, to rewire a critic the same way.
    """
    moved = {id(leaf): [leaf] for leaf in _leaves(policy)}
    new = policy
    for role in ("observation", "action", "hidden"):
        quantizer = quantizers[role]
        if quantizer is None:
            continue
        _check_role(quantizer, role)
        _check_not_quantized(new, codes[role])
        new, replacements = _insert_role(new, role, quantizer, keys[role], codes[role])
        moved = {k: [m for old in v for m in replacements.get(id(old), [old])] for k, v in moved.items()}
    return new, moved


def _insert_role(root, role: str, quantizer: Quantizer, key: NestedKey | None, code_key: NestedKey):
    """One insertion: OQ on the observation key, AQ on the deterministic action key (found from
    ``key`` when None), HQ around the RNN (``key``: its hidden key, when there are several)."""
    if role == "hidden":
        return _insert_hidden(root, quantizer, key, code_key)
    if role == "action":
        key = _deterministic_action_key(root, key, quantizer.in_features)
    return _insert_on_key(root, key, quantizer, code_key)


# --- public API -----------------------------------------------------------------------------------
def insert_quantizers(policy: TensorDictSequential, observation: Quantizer | None = None, action: Quantizer | None = None,
                      hidden: Quantizer | None = None, *, critic: TensorDictModuleBase | None = None,
                      observation_key: NestedKey = "observation", action_key: NestedKey | None = None,
                      hidden_key: NestedKey | None = None, code_keys: dict | None = None,
                      example_input: TensorDictBase | None = None):
    """A new policy with the given quantizers inserted (parameters shared with ``policy``).

    Args:
        policy: a ``TensorDictSequential`` / ``ProbabilisticActor`` (see the module docstring).
        observation, action, hidden: the OQ, AQ and HQ to insert (``None``: not inserted).
        critic: optional critic rewired consistently; only modules it shares with the policy are
            touched (a shared RNN gets the same HQ wrapper, a shared reader of the observation the
            same OQ). A critic sharing nothing (the DOB-net's) is returned as is, the same object.
        observation_key: the observation key quantized by OQ.
        action_key: the deterministic action key quantized by AQ (default: found, see above).
        hidden_key: the hidden-state key of the RNN to quantize, when the policy has several.
        code_keys: overrides of the code keys ``{"observation": ..., "action": ..., "hidden": ...}``.
        example_input: optional tensordict for a dry run that checks the quantizer widths now.
            Without it, widths are checked here wherever the structure tells them (an RNN's input,
            a first or last ``Linear``, a module declaring ``in_widths`` or ``out_features``, as
            the DOB-net's do) and otherwise at the first call.

    Returns:
        the new policy, or ``(policy, critic)`` when ``critic`` is given.

    Keys written: ``observation_quantized`` + ``observation_code`` (OQ), the action key in place +
    ``action_code`` (AQ), the RNN output and ``("next", <hidden key>)`` in place + ``hidden_code`` (HQ).

    Examples:
        >>> from torchrl_a2.modules import DOBNet, DOBNetConfig, action_quantizer, hidden_quantizer
        >>> net = DOBNet(DOBNetConfig(hidden_size=16, head_cells=(16,)))
        >>> actor = insert_quantizers(net.actor, action=action_quantizer(seed=0),
        ...                           hidden=hidden_quantizer(16, 8, (16,), (16,), seed=0))
        >>> [k for k in actor.out_keys if str(k).endswith("_code")]
        ['hidden_code', 'action_code']
    """
    _check_supported(policy)
    codes = {**DEFAULT_CODE_KEYS, **(code_keys or {})}
    quantizers = {"observation": observation, "action": action, "hidden": hidden}
    keys = {"observation": observation_key, "action": action_key, "hidden": hidden_key}
    new, moved = _insert_all(policy, quantizers, keys, codes)
    if example_input is not None:
        with torch.no_grad():
            new(example_input.clone())
    if critic is None:
        return new
    return new, _rewire_critic(critic, moved, new)


def _rewire_critic(critic, moved: dict, policy):
    """The critic with the policy's leaves it shares swapped for their quantized replacements."""
    if not _is_container(critic):
        return critic  # a single module is no sequence to share leaves with
    _check_supported(critic)
    new = _apply(critic, moved)
    # A shared module re-keyed to read "<key>_quantized" needs the quantizer writing it in front.
    leaves = _leaves(new)
    for q in (leaf for leaf in _leaves(policy) if isinstance(leaf, QuantizerModule)):
        out = q.out_keys[0]
        readers = [leaf for leaf in leaves if out in leaf.in_keys]
        if out != q.in_keys[0] and readers and not any(leaf is q for leaf in leaves):
            new = _apply(new, {id(readers[0]): [q, readers[0]]})
            leaves = _leaves(new)
    return new


def strip_quantizers(policy: TensorDictSequential) -> TensorDictSequential:
    """The inverse of :func:`insert_quantizers`: a new policy without OQ / AQ / HQ (parameters shared).

    Examples:
        >>> from torchrl_a2.modules import DOBNet, DOBNetConfig, action_quantizer
        >>> net = DOBNet(DOBNetConfig(hidden_size=16, head_cells=(16,)))
        >>> plain = strip_quantizers(insert_quantizers(net.policy, action=action_quantizer(seed=0)))
        >>> "action_code" in plain.out_keys
        False
    """
    _check_supported(policy)

    def fn(leaf):
        if isinstance(leaf, QuantizerModule):
            return []
        if isinstance(leaf, QuantizedRNNModule):
            return [_restore_in_keys(leaf.rnn)]
        return [_restore_in_keys(leaf)]

    return _rebuild_root(policy, fn)


def find_quantizers(policy) -> dict[NestedKey, Quantizer]:
    """The QBNs inside ``policy`` by code key (``{"observation_code": OQ, "hidden_code": HQ, ...}``)."""
    found: dict[NestedKey, Quantizer] = {}
    for leaf in _leaves(policy):
        if isinstance(leaf, QuantizerModule):
            found[leaf.code_key] = leaf.qbn
        elif isinstance(leaf, QuantizedRNNModule):
            found[leaf.code_key] = leaf.hq
    return found
