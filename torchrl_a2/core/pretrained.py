"""Checkpoints shipped inside the package.

* ``"dobnet"``: the continuous DOB-net (:class:`~torchrl_a2.modules.DOBNet`).
* ``"quantized"``: the same net with near-lossless fitted quantizers (64-digit OQ, 640-digit HQ,
  81-action AQ): it keeps the net's quality (R +6.7%), but its codes never repeat, so its machine
  shows little structure and cannot be checked against it (``--explain quantized``).
* ``"coarse"``: the DOB-net retrained with coarse OQ and HQ learned in the closed loop (12 and 24
  ternary units, :func:`~torchrl_a2.training.train_coarse_codes`), the same AQ. Its codes repeat
  and its machine can be checked: extracted from 4,000 episodes it agrees with the net on 60% of
  the steps of held-out episodes. It regulates worse than DOB+PD (R 3.16 against 1.41), which is
  why the pipeline explains it only when asked (``torchrl-a2 pipeline --explain coarse``;
  docs/reproduction.md, "Coarse codes").
* ``"axis_machine"``: a Moore machine network shared by the three axes
  (:class:`~torchrl_a2.modules.AxisMooreNet`: an 8-digit observation code, 8 ternary state units,
  27 action levels), trained to imitate the DOB-net, then finetuned with the task loss added
  (:func:`~torchrl_a2.training.imitate_axis_machine`, ``task_weight``); the net the default pipeline explained before
  ``hybrid_machine``. It beats DOB+PD (R 1.110 against 1.409), and its machine, extracted from 4,000
  episodes, picks its action on 99.3% of the steps of held-out episodes
  (docs/reproduction.md, "A Moore machine network per axis").
* ``"hybrid_machine"``: a hybrid Moore machine network shared by the three axes
  (:class:`~torchrl_a2.modules.HybridMooreNet`: a 9-digit code of each axis's position, velocity and
  disturbance-observer estimate, 8 ternary state units, 3 modes, an affine law in the linear mode),
  trained to imitate the DOB-net (its mode weighted 3 times), then with the task loss added; the net
  the default pipeline explains. Its extracted machine, run alone as a hybrid controller's switching,
  regulates at R 0.866 (DOB+PD with lead 1.024), agrees with the net on 99.95% of held-out steps and
  with the DOB-net's regime on 95.1%
  (docs/reproduction.md, "A hybrid controller whose switching is the extracted machine").

Examples:
    >>> net = load_pretrained("dobnet")
    >>> type(net).__name__
    'DOBNet'
    >>> pretrained_payload("dobnet")["metrics"]["evaluation"]["regulation_error"]["mean"] < 1.0
    True
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["pretrained_path", "load_pretrained", "pretrained_payload", "PRETRAINED", "QUANTIZED_PRETRAINED",
           "EXPLAINABLE_PRETRAINED", "RECURRENT_PRETRAINED"]

PRETRAINED = {"dobnet": "dobnet.pt", "quantized": "quantized_dobnet.pt", "coarse": "coarse_dobnet.pt",
              "axis_machine": "axis_machine.pt", "hybrid_machine": "hybrid_machine.pt", "parity_gru": "parity_gru.pt",
              "masked_cartpole_gru": "masked_cartpole_gru.pt", "masked_pendulum_gru": "masked_pendulum_gru.pt"}
#: The shipped quantized DOB-nets.
QUANTIZED_PRETRAINED = ("quantized", "coarse")
#: The shipped nets a pipeline from the shipped nets can explain (``explain``).
EXPLAINABLE_PRETRAINED = (*QUANTIZED_PRETRAINED, "axis_machine", "hybrid_machine")
#: The shipped standard TorchRL recurrent policies, trained by PPO (not by the package's recipes).
RECURRENT_PRETRAINED = ("parity_gru", "masked_cartpole_gru", "masked_pendulum_gru")


def pretrained_path(name: str) -> Path:
    """Path of a shipped checkpoint."""
    if name not in PRETRAINED:
        raise ValueError(f"unknown pretrained model {name!r}; available: {sorted(PRETRAINED)}")
    path = Path(str(resources.files("torchrl_a2").joinpath("assets", PRETRAINED[name])))
    if not path.is_file():
        raise FileNotFoundError(f"shipped checkpoint {path} is missing from this installation")
    return path


def _load(name: str, device=None):
    from torchrl_a2.core.checkpoint import load_with_payload

    return load_with_payload(pretrained_path(name), device)


def load_pretrained(name: str = "dobnet", device=None):
    """Loads a shipped model on ``device`` (``cpu``, ``auto``, ``cuda[:N]``) and returns the module.

    ``dobnet`` gives a :class:`~torchrl_a2.modules.DOBNet`; ``quantized`` and ``coarse`` a
    :class:`~torchrl_a2.modules.quantized.QuantizedDOBNet`; ``axis_machine`` an
    :class:`~torchrl_a2.modules.AxisMooreNet`; ``hybrid_machine`` a :class:`~torchrl_a2.modules.HybridMooreNet`; ``parity_gru``, ``masked_cartpole_gru`` and
    ``masked_pendulum_gru`` (continuous torque, a ``TanhNormal``) a TorchRL ``ProbabilisticActor`` (with its env factory:
    :func:`~torchrl_a2.modules.recurrent_policies.load_recurrent_policy`). Its checkpoint payload
    (recipe, metrics) is :func:`pretrained_payload`.
    """
    return _load(name, device)[0]


def pretrained_payload(name: str = "dobnet") -> dict:
    """The shipped checkpoint's payload: its config, recipe and measured metrics."""
    return _load(name)[1]
