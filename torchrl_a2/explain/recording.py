"""Recording the codes of any quantized TorchRL policy: the ``[E, T]`` TensorDict the analysis reads.

It runs the policy in an env, so it lives with the explanation machinery; the analysis keeps the
records' files (:mod:`torchrl_a2.analysis.recording`) and a lazy alias of :func:`record_codes`.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule, TensorDictSequential
    >>> from torchrl.envs import GymEnv
    >>> from torchrl.modules import GRUModule
    >>> from torchrl_a2.modules.graph import insert_quantizers
    >>> from torchrl_a2.modules import hidden_quantizer, observation_quantizer
    >>> gru = GRUModule(4, 8, in_keys=["observation", "recurrent_state", "is_init"],
    ...                 out_keys=["features", ("next", "recurrent_state")])
    >>> head = TensorDictModule(torch.nn.Linear(8, 2), ["features"], ["logits"])
    >>> act = TensorDictModule(lambda z: torch.nn.functional.one_hot(z.argmax(-1), 2), ["logits"], ["action"])
    >>> policy = insert_quantizers(TensorDictSequential(gru, head, act), observation=observation_quantizer(4, 6, seed=0),
    ...                            hidden=hidden_quantizer(8, 5, (8,), (8,), seed=0))
    >>> codes = record_codes(policy, GymEnv("CartPole-v1"), episodes=2, seed=0, max_steps=20, action_code_key="action")
    >>> codes.shape[0], codes["hidden_code"].shape[-1], bool(codes["mask"][:, 0].all())
    (2, 6, True)
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_a2.analysis._data import EXTRA_KEYS
from torchrl_a2.core.devices import module_device
from torchrl_a2.core.progress import rollout_bar
from torchrl_a2.keys import ACTION_CODE, HIDDEN_CODE, INITIAL_ACTION_CODE, OBSERVATION_CODE

from .envs import policy_env

__all__ = ["record_codes"]


def _quantizer_of(policy, code_key: str):
    """The quantizer writing ``code_key`` inside ``policy`` (a module with ``code_key`` and a QBN as
    ``qbn`` or ``hq``, as ``insert_quantizers`` inserts them), or None."""
    for module in policy.modules():
        if getattr(module, "code_key", None) == code_key:
            return getattr(module, "hq", None) or getattr(module, "qbn", None)
    return None


def record_codes(policy, env: EnvBase, episodes: int | None = None, seed: int | None = None, *,
                 max_steps: int = 1000, action_code_key: str = ACTION_CODE) -> TensorDict:
    """Rollouts of a quantized policy as the analysis reads them: a TensorDict ``[E, T]``.

    Runs ``policy`` deterministically in ``env`` (one episode per env row, ``episodes / N`` rollouts
    of the env's batch ``N``; ``env.set_seed(seed)`` first when ``seed`` is given) until every
    episode has ended or ``max_steps``. ``InitTracker`` and the policy's recurrent-state primers are
    added when ``env`` lacks them.

    Returns ``observation_code``, ``hidden_code`` (one extra unit, 0 for every recorded state),
    ``action_code`` (read from ``action_code_key``: AQ's code, or e.g. ``"action"`` for a one-hot
    discrete action that is its own code), ``mask`` (the steps up to and including each episode's
    first ``done``), ``initial_hidden_code`` (the all-zero state every episode starts from: HQ's code
    of it, flagged by the extra unit 1, a state of its own), ``initial_action_code`` when an AQ
    is inserted (its code of the zero action applied before the first step), and ``action``,
    ``observation`` and ``disturbance`` when the rollout holds them: what
    :meth:`MooreMachine.from_rollouts` takes.
    """
    n = max(int(env.batch_size.numel()), 1)
    episodes = n if episodes is None else episodes
    if not isinstance(episodes, int) or episodes < 1 or episodes % n:
        raise ValueError(f"episodes must be a positive multiple of the env batch size ({n}), got {episodes!r}")
    hq = _quantizer_of(policy, HIDDEN_CODE)
    if hq is None:
        raise ValueError("record_codes needs a policy with a hidden-state quantizer writing 'hidden_code' "
                         "(torchrl_a2.modules.graph.insert_quantizers(policy, hidden=...))")
    if seed is not None:
        env.set_seed(seed)
    td = _rollouts(policy, env, episodes // n, n, max_steps)
    for key in (OBSERVATION_CODE, HIDDEN_CODE, action_code_key):
        if key not in td.keys():
            raise ValueError(f"the policy's rollout has no {key!r}: insert the quantizer writing it, or pass "
                             f"action_code_key= (e.g. 'action' for a one-hot discrete action)")
    out = _codes(td, hq, action_code_key)
    aq = _quantizer_of(policy, ACTION_CODE) if action_code_key == ACTION_CODE else None
    if aq is not None:
        out[INITIAL_ACTION_CODE] = _initial_action_code(aq, *out.shape, out[HIDDEN_CODE].device)
    for key in EXTRA_KEYS:
        if key in td.keys():
            out[key] = td[key]
    return out


def _rollouts(policy, env: EnvBase, rollouts: int, n: int, max_steps: int) -> TensorDictBase:
    """``rollouts`` deterministic rollouts of ``policy`` in ``env`` (batch ``n``), as one ``[E, T]``
    TensorDict; a rollout that ended earlier than the longest is padded (``_valid`` marks its real steps)."""
    run_env = policy_env(env, policy)
    chunks = []
    with rollout_bar(rollouts * n * max_steps, "record") as bar, torch.no_grad(), \
            set_exploration_type(ExplorationType.DETERMINISTIC):
        for i in range(rollouts):
            td = run_env.rollout(max_steps, policy, break_when_any_done=False, break_when_all_done=True,
                                 callback=bar)
            bar.finish_rollout((i + 1) * n * max_steps)
            chunks.append(td.reshape(n, td.shape[-1]) if td.ndim != 2 else td)
    steps = max(td.shape[-1] for td in chunks)
    if any(td.shape[-1] != steps for td in chunks):  # an earlier end in one rollout: pad it, masked out
        chunks = [_pad(td, steps) for td in chunks]
    return torch.cat(chunks, 0)


def _codes(td: TensorDictBase, hq, action_code_key: str) -> TensorDict:
    """The codes, mask and initial hidden code of the rollouts ``td`` ``[E, T]`` (``hq``: the HQ)."""
    E, T = td.shape
    done = td["next", "done"].reshape(E, T).long()
    mask = ((done.cumsum(1) - done) == 0) & td.get("_valid", torch.ones(E, T, dtype=torch.bool, device=done.device))
    hidden = td[HIDDEN_CODE]
    with torch.no_grad():
        zero_state = torch.zeros(E, hq.in_features, device=module_device(hq) or hidden.device)
        initial = torch.cat([hq.encode(zero_state).to(hidden.device), hidden.new_ones(E, 1)], -1)
    return TensorDict(
        observation_code=td[OBSERVATION_CODE], hidden_code=torch.cat([hidden, hidden.new_zeros(E, T, 1)], -1),
        action_code=td[action_code_key].to(hidden.dtype), mask=mask,
        # per-episode codes, repeated along time to live in the [E, T] TensorDict
        initial_hidden_code=initial.unsqueeze(1).expand(E, T, -1), batch_size=[E, T])


def _initial_action_code(aq, E: int, T: int, device) -> torch.Tensor:
    """AQ's code of the zero action applied before the first step, ``[E, T, code]`` on ``device``."""
    with torch.no_grad():
        zero = aq.encode(torch.zeros(1, aq.in_features, device=module_device(aq) or device))
        zero = zero.to(device).expand(E, -1)
    return zero.unsqueeze(1).expand(E, T, -1)


def _pad(td: TensorDictBase, steps: int) -> TensorDictBase:
    """``td [N, T']`` padded to ``[N, steps]`` by repeating its last step, marked invalid."""
    extra = steps - td.shape[-1]
    td = td.set("_valid", torch.ones(td.shape, dtype=torch.bool))
    if not extra:
        return td
    tail = td[:, -1:].expand(td.shape[0], extra).clone().set("_valid", torch.zeros(td.shape[0], extra, dtype=torch.bool))
    return torch.cat([td, tail], 1)
