"""Step two (and four) of A²: record a policy's observations, actions and hidden states, train QBNs on them.

``collect_rollout_data`` runs full episodes of a (continuous or partly quantized) policy in the
package's env and keeps flat samples ``[episodes * steps]`` in TorchRL storage: a ``ReplayBuffer``
over ``LazyTensorStorage`` in memory, or over a TensorDict memmap on disk when ``path`` is given
(reload it with :func:`load_rollout_data`). ``train_quantizer`` fits a QBN to one of those keys,
with the plain reconstruction loss or the recursive loss of the paper's HQ. ``refine_codebook``
then moves a narrow-code QBN (AQ) towards the nearest-code quantizer of its data.
"""
from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import TensorStorage
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_a2.core.devices import on_device, resolve_device
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import make_policy_env
from torchrl_a2.modules.quantization import QBN, BalancedTernaryQuantizer, QuantizedRNNModule
from torchrl_a2.training.loop import LoopSettings, Recipe, train

__all__ = ["collect_rollout_data", "load_rollout_data", "train_quantizer", "refine_codebook", "fit_balanced_ternary",
           "ternary_codes", "recursive_loss", "rollout_keys", "MAX_LISTED_CODE_WIDTH"]

#: The sample names ``collect_rollout_data`` understands, and the rollout entries they come from.
#: ``hidden`` is the RNN state the step produced (what HQ quantizes), flattened to ``[L * H]``.
_KNOWN_KEYS = ("observation", "action", "hidden")


def rollout_keys(policy) -> dict[str, object]:
    """Where each sample name is read in a rollout of ``policy``: ``{"hidden": ("next", "recurrent_state"), ...}``."""
    from torchrl.modules import GRUModule, LSTMModule

    keys: dict[str, object] = {"observation": "observation", "action": "action"}
    for module in policy.modules():
        if isinstance(module, QuantizedRNNModule):
            keys["hidden"] = module.rnn.out_keys[1]
            break
        if isinstance(module, (GRUModule, LSTMModule)):
            keys["hidden"] = module.out_keys[1]
            break
    return keys


def _sample(td: TensorDictBase, name: str, source) -> torch.Tensor:
    if source not in td.keys(include_nested=True):
        raise ValueError(f"the rollout has no {source!r} for {name!r}; its keys are "
                         f"{sorted(map(str, td.keys(include_nested=True, leaves_only=True)))}")
    value = td.get(source)
    # [E, T, *shape] -> [E * T, features]: the hidden state [L, H] becomes one L * H vector.
    return value.reshape(value.shape[0] * value.shape[1], -1)


def collect_rollout_data(policy, episodes: int, seed: int, platform: PlatformConfig | None = None,
                         keys: Sequence[str] | dict = _KNOWN_KEYS, batch_size: int = 256,
                         path: str | Path | None = None, progress: bool = False, device=None) -> ReplayBuffer:
    """Runs ``episodes`` full episodes of ``policy`` (deterministic) and stores per-step samples.

    Args:
        policy: a TensorDict policy (``DOBNet.policy``, ``DOBNet.actor``, a quantized one, ...).
        episodes: number of episodes.
        seed: seeds the episodes (chunk ``i`` uses ``seed * 1_000_003 + i``, as ``evaluate`` does).
        platform: the env config (default :class:`PlatformConfig`).
        keys: sample names among ``observation``, ``action`` (the deterministic action the env
            receives), ``hidden`` (the RNN state produced at the step, ``[L * H]``), or a mapping
            ``{name: rollout key}`` for anything else a rollout holds (e.g. ``{"code": "hidden_code"}``).
        batch_size: episodes simulated at once.
        path: if given, the samples are written there as a TensorDict memmap.
        progress: show a tqdm bar over chunks.
        device: where the env, the policy and the replay storage live (``cpu``, ``auto``,
            ``cuda[:N]``); CPU results are unchanged. A policy elsewhere runs as a copy moved there;
            a memmap (``path``) is always written on the CPU.

    Returns:
        a ``ReplayBuffer`` holding ``episodes * max_steps`` samples with one ``[N, features]`` entry
        per name plus ``episode`` and ``step`` (int64) indices, on ``device`` (without ``path``).

    Examples:
        >>> from torchrl_a2.modules import DOBNet, DOBNetConfig
        >>> net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
        >>> rb = collect_rollout_data(net.policy, episodes=2, seed=0)
        >>> data = rb[:]
        >>> data["observation"].shape, data["hidden"].shape
        (torch.Size([400, 6]), torch.Size([400, 8]))
    """
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    device = resolve_device(device)
    platform = platform if platform is not None else PlatformConfig()
    sources = _sources(rollout_keys(policy), keys)
    policy = on_device(policy, device)  # recorded, not trained: the caller's module stays where it is
    data = _rollout_samples(policy, episodes, seed, platform, sources, batch_size, progress, device)
    if path is not None:
        if device.type != "cpu":  # a memmap lives on the CPU (and a CPU one keeps its metadata as before)
            data = data.cpu()
        data = data.memmap_(str(path))
        return ReplayBuffer(storage=TensorStorage(data), batch_size=None)
    buffer = ReplayBuffer(storage=LazyTensorStorage(data.shape[0], device=device))
    buffer.extend(data)
    return buffer


def _sources(known: dict, keys: Sequence[str] | dict) -> dict:
    """``{sample name: rollout key}`` for ``keys`` (a mapping is taken as given; names must be ``known``)."""
    if isinstance(keys, dict):
        return dict(keys)
    unknown = [k for k in keys if k not in known]
    if unknown:
        raise ValueError(f"unknown sample names {unknown}: choose among {list(known)} or pass a "
                         "{name: rollout key} mapping")
    return {k: known[k] for k in keys}


def _rollout_samples(policy, episodes: int, seed: int, platform: PlatformConfig, sources: dict, batch_size: int,
                     progress: bool, device: torch.device) -> TensorDict:
    """The flat samples ``[episodes * steps]`` of ``policy``'s deterministic episodes, in chunks of ``batch_size``."""
    steps = platform.max_steps
    chunks = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for i in tqdm(range(math.ceil(episodes / batch_size)), desc="rollouts", disable=not progress):
            n = min(batch_size, episodes - i * batch_size)
            env = make_policy_env(DisturbedPlatformEnv(n, platform, device=device, seed=seed * 1_000_003 + i), policy)
            td = env.rollout(steps, policy, break_when_any_done=False)
            sample = {name: _sample(td, name, src) for name, src in sources.items()}
            index = torch.arange(n * steps, device=device)
            sample["episode"] = index // steps + i * batch_size
            sample["step"] = index % steps
            chunks.append(TensorDict(sample, batch_size=[n * steps]))
    return torch.cat(chunks, 0)


def load_rollout_data(path: str | Path) -> ReplayBuffer:
    """The ``ReplayBuffer`` over a memmap written by ``collect_rollout_data(..., path=path)``."""
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"{path}: no rollout dataset (a TensorDict memmap folder) there")
    data = TensorDict.load_memmap(str(path))
    return ReplayBuffer(storage=TensorStorage(data), batch_size=None)


def recursive_loss(qbn: QBN, h: torch.Tensor, eta: float = 10.0) -> torch.Tensor:
    """``mse(h, QBN(h)) + eta * mse(h, QBN(QBN(h)))``: the paper's HQ loss (squared-error means).

    The second term asks the reconstruction to be (nearly) a fixed point, so a quantized hidden
    state fed back through the recurrence keeps its code.
    """
    once, _ = qbn(h)
    twice, _ = qbn(once)
    return torch.nn.functional.mse_loss(once, h) + eta * torch.nn.functional.mse_loss(twice, h)


class _StandardizedQBN(torch.nn.Module):
    """A QBN seen in standardized units while it trains (before its scaling is folded in).

    An unbounded QBN maps standardized inputs to standardized outputs directly; a bounded one
    writes raw values, which are standardized here so that the loss (and the recursive loss's
    second pass) stays in one set of units.
    """

    def __init__(self, qbn: QBN, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.qbn, self.mean, self.std = qbn, mean, std

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out, code = self.qbn(z)
        return (out if self.qbn.output_bound is None else (out - self.mean) / self.std), code


def _as_tensor(data, key: str) -> torch.Tensor:
    if isinstance(data, ReplayBuffer):
        data = data[:]
    if isinstance(data, TensorDictBase):
        if key not in data.keys(include_nested=True):
            raise ValueError(f"no {key!r} in the data; its keys are {list(data.keys(include_nested=True))}")
        data = data.get(key)
    if not isinstance(data, torch.Tensor):
        raise ValueError(f"data must be a ReplayBuffer, a TensorDict or a tensor, got {type(data).__name__}")
    return data.reshape(data.shape[0], -1).float() if data.dim() != 2 else data.float()


def _require_trained_kind(qbn: QBN) -> None:
    if isinstance(qbn, BalancedTernaryQuantizer):
        raise ValueError(f"the {qbn.role} quantizer is a BalancedTernaryQuantizer: it is fitted (fit_balanced_ternary), "
                         "not trained")
    if not isinstance(qbn, QBN):
        raise ValueError(f"only a QBN is trained here, got {type(qbn).__name__}")


def _samples(qbn: QBN, data, key: str) -> torch.Tensor:
    """``data[key]`` as ``[N, F]``, refused unless ``F`` is what ``qbn`` reads (and ``qbn`` trains)."""
    _require_trained_kind(qbn)
    x = _as_tensor(data, key)
    if x.shape[-1] != qbn.in_features:
        raise ValueError(f"{qbn.role} quantizer has in_features={qbn.in_features} but {key!r} has width {x.shape[-1]}")
    return x


@torch.no_grad()
def _reconstruction_mse(qbn: QBN, x: torch.Tensor) -> float:
    """``mse(x, QBN(x))`` over ``x [N, F]``, in chunks."""
    return torch.cat([(qbn(chunk)[0] - chunk).pow(2).mean(1) for chunk in x.split(4096)]).mean().item()


def _make_optimizer(optimizer, params, lr: float) -> torch.optim.Optimizer:
    if callable(optimizer) and not isinstance(optimizer, str):
        return optimizer(params, lr=lr)
    if optimizer == "adam":
        return torch.optim.Adam(params, lr=lr)
    if optimizer == "sgd":
        return torch.optim.SGD(params, lr=lr)
    raise ValueError(f"optimizer must be 'adam', 'sgd' or a torch.optim class, got {optimizer!r}")


def train_quantizer(qbn: QBN, data, key: str, steps: int | None = None, epochs: int | None = None,
                    lr: float = 1e-3, batch_size: int = 256, seed: int = 0, loss: str = "mse", eta: float = 10.0,
                    optimizer: str | Callable = "adam", lr_min: float | None = None, standardize: bool = False,
                    progress: bool = True, logger: Logger | None = None, log_every: int = 50,
                    device=None) -> float:
    """Trains ``qbn`` to reconstruct ``data[key]``; returns the final train MSE ``mse(x, QBN(x))``.

    Args:
        qbn: the autoencoder (trained in place).
        data: a ``ReplayBuffer`` / ``TensorDict`` from :func:`collect_rollout_data`, or a tensor ``[N, F]``.
        key: the entry trained on (``observation``, ``action``, ``hidden``).
        steps: gradient steps; or ``epochs`` passes over shuffled data (one of them, default 1000 steps).
        lr: learning rate.
        batch_size: minibatch size.
        seed: seeds the minibatch order (the QBN's init has its own seed).
        loss: ``"mse"`` (plain reconstruction, OQ / AQ) or ``"recursive"`` (the paper's HQ loss).
        eta: weight of the second reconstruction in the recursive loss.
        optimizer: ``"adam"`` (default), ``"sgd"`` (the paper's HQ: SGD, lr 1e-4, slow) or a
            ``torch.optim`` class.
        lr_min: if given, the learning rate follows a cosine from ``lr`` down to ``lr_min``.
        standardize: train on ``(x - mean) / std`` (per feature, from ``data``) with the loss in those
            units, then fold the scaling into the QBN (:meth:`QBN.fold_standardization`), which keeps
            reading raw values. Without it, small-variance features (velocities, some GRU units)
            get little of the code, and those are often what the policy is sensitive to.
        progress: show a tqdm bar.
        logger: a TorchRL logger; ``qbn/<key>/loss`` is logged every ``log_every`` steps.
        device: where the QBN and its data live while it trains (``cpu``, ``auto``, ``cuda[:N]``);
            CPU results are unchanged. ``qbn`` is moved there in place; the minibatch order is drawn
            on the CPU (the same order on every device).

    Examples:
        >>> from torchrl_a2.modules import action_quantizer
        >>> x = torch.rand(256, 3, generator=torch.Generator().manual_seed(0)) * 4 - 2
        >>> aq = action_quantizer(seed=0)
        >>> before = (aq(x)[0] - x).pow(2).mean().item()
        >>> train_quantizer(aq, x, "action", steps=200, lr=3e-3, progress=False) < before
        True
    """
    _check_training(loss, steps, epochs)
    device = resolve_device(device)
    x = _samples(qbn, data, key).to(device)
    qbn.to(device)
    batch_size = min(batch_size, x.shape[0])
    total = epochs * math.ceil(x.shape[0] / batch_size) if epochs is not None else (1000 if steps is None else steps)
    opt = _make_optimizer(optimizer, qbn.parameters(), lr)
    recipe = _QuantizerRecipe(qbn, x, key, batch_size, seed, loss, eta, standardize)
    qbn.train()
    if total > 0:
        train(recipe, qbn, opt, LoopSettings(total, log_every=log_every, counter=None),
              schedule=_quantizer_cosine(lr, lr_min, total), logger=logger, progress=progress)
    qbn.eval()
    recipe.fold_standardization()
    mse = _reconstruction_mse(qbn, x)
    if logger is not None:
        logger.log_scalar(f"qbn/{key}/final_mse", mse, step=total)
    return mse


def _check_training(loss: str, steps: int | None, epochs: int | None) -> None:
    """Refuses what :func:`train_quantizer` cannot train with: an unknown loss, or both steps and epochs."""
    if loss not in ("mse", "recursive"):
        raise ValueError(f"loss must be 'mse' or 'recursive', got {loss!r}")
    if steps is not None and epochs is not None:
        raise ValueError("pass steps or epochs, not both")


def _quantizer_cosine(lr: float, lr_min: float | None, total: int) -> Callable[[int], float] | None:
    """:func:`train_quantizer`'s rate at each step: a cosine from ``lr`` to ``lr_min`` (None: no schedule)."""
    if lr_min is None:
        return None
    # common.cosine_lr's formula with another operation order: switching to it moves the rate by 1e-19
    # and the shipped quantizers would no longer retrain bit for bit.
    return lambda step: lr_min + 0.5 * (lr - lr_min) * (1 + math.cos(math.pi * step / total))


class _QuantizerRecipe(Recipe):
    """A QBN's reconstruction of shuffled minibatches, a new order each pass over the samples; with
    ``standardize``, in standardized units until :meth:`fold_standardization` (see :func:`train_quantizer`)."""

    def __init__(self, qbn: QBN, x: torch.Tensor, key: str, batch_size: int, seed: int, loss: str, eta: float,
                 standardize: bool):
        self.qbn, self.model, self.x, self.batch_size, self.kind, self.eta = qbn, qbn, x, batch_size, loss, eta
        self.name, self.desc, self.per_epoch = f"qbn/{key}", f"train {qbn.role} QBN", math.ceil(x.shape[0] / batch_size)
        self.generator, self.order = torch.Generator().manual_seed(seed), torch.empty(0, dtype=torch.long)
        self.scale = (x.mean(0), x.std(0).clamp_min(1e-6)) if standardize else None
        if self.scale is not None:
            self.x, self.model = (x - self.scale[0]) / self.scale[1], _StandardizedQBN(qbn, *self.scale)
            qbn.fold_standardization(*self.scale, inverse=True)  # a QBN reads raw values; train it in these units

    def collect(self, iteration: int) -> torch.Tensor:
        pos = iteration % self.per_epoch
        if pos == 0:
            self.order = torch.randperm(self.x.shape[0], generator=self.generator).to(self.x.device)
        return self.x[self.order[pos * self.batch_size:(pos + 1) * self.batch_size]]

    def loss(self, batch, iteration: int, update: int) -> torch.Tensor:
        if self.kind == "recursive":
            return recursive_loss(self.model, batch, self.eta)
        return torch.nn.functional.mse_loss(self.model(batch)[0], batch)

    def postfix(self, record: dict, summary: dict) -> dict:
        return {"loss": f"{record['loss']:.3g}"}

    def fold_standardization(self) -> None:
        """Folds the standardization back into the QBN, which then reads (and writes) raw values."""
        if self.scale is not None:
            self.qbn.fold_standardization(*self.scale)


#: The widest code :func:`refine_codebook` lists all codes of (``3**10``): AQ-sized codes, not OQ/HQ ones.
MAX_LISTED_CODE_WIDTH = 10


def fit_balanced_ternary(data, key: str, code_width: int, role: str = "generic") -> tuple[BalancedTernaryQuantizer, float]:
    """:meth:`BalancedTernaryQuantizer.fit <torchrl_a2.modules.quantization.BalancedTernaryQuantizer.fit>` on ``data[key]``:
    ``(quantizer, its MSE on the data)``.

    ``data`` is what :func:`train_quantizer` reads (a replay buffer, a TensorDict or a tensor).

    Examples:
        >>> from tensordict import TensorDict
        >>> q, mse = fit_balanced_ternary(TensorDict(action=torch.rand(500, 3)), "action", 24, "action")
        >>> q.code_width, mse < 1e-5
        (24, True)
    """
    x = _as_tensor(data, key)
    qbn = BalancedTernaryQuantizer.fit(x, code_width, role).to(x.device)  # fitted on the data's device
    return qbn, _reconstruction_mse(qbn, x)


def ternary_codes(width: int) -> torch.Tensor:
    """Every ternary code of ``width`` units, ``[3**width, width]`` (values in ``{-1, 0, 1}``).

    Examples:
        >>> ternary_codes(2).shape
        torch.Size([9, 2])
    """
    return torch.tensor(list(itertools.product((-1.0, 0.0, 1.0), repeat=width)))


def refine_codebook(qbn: QBN, data, key: str, rounds: int = 10, steps: int = 2000, lr: float = 1e-3,
                    batch_size: int = 512, seed: int = 0, progress: bool = True,
                    logger: Logger | None = None, device=None) -> float:
    """Lloyd refinement of a QBN whose ``3**code_width`` codes can be listed; returns the final MSE.

    Each round runs k-means's two steps on the QBN's own layers: the decoder regresses every sample
    from its (fixed) code, so each code decodes towards the mean of its samples; then the encoder
    learns to give every sample the code whose decoding is nearest (its Tanh* output regressed on
    that code). Straight-through training alone leaves codes unused and cells far from their
    samples' mean: on the DOB-net's actions it ends at 4x the MSE of k-means with 81 centroids, and
    the closed loop pays for it (``docs/reproduction.md``). Use it after :func:`train_quantizer`.

    Args:
        qbn: a trained QBN with ``3**code_width <= 3**10`` (refined in place).
        data, key: as for :func:`train_quantizer` (raw units: the ones the policy reads and writes).
        rounds: decoder-then-encoder rounds.
        steps: Adam steps of each half-round.
        lr, batch_size: of those steps.
        seed: seeds the minibatches.
        progress: show a tqdm bar over rounds.
        logger: a TorchRL logger; ``qbn/<key>/refine_mse`` is logged after every round.
        device: where the QBN and its data live (``cpu``, ``auto``, ``cuda[:N]``); CPU results are
            unchanged. ``qbn`` is moved there in place; the minibatches are drawn on the CPU.

    Examples:
        >>> from torchrl_a2.modules import action_quantizer
        >>> x = torch.rand(2048, 3, generator=torch.Generator().manual_seed(0)) * 4 - 2
        >>> aq = action_quantizer(seed=0)
        >>> st = train_quantizer(aq, x, "action", steps=300, lr=3e-3, progress=False)
        >>> refine_codebook(aq, x, "action", rounds=3, steps=300, progress=False) < st
        True
    """
    _check_refinable(qbn, rounds, steps)
    device = resolve_device(device)
    x = _samples(qbn, data, key).to(device)
    qbn.to(device)
    codes = ternary_codes(qbn.code_width).to(device)
    generator = torch.Generator().manual_seed(seed)
    batch_size = min(batch_size, x.shape[0])

    def fit(module, inputs, targets):
        train(_RegressionRecipe(module, inputs, targets, batch_size, generator), module,
              torch.optim.Adam(module.parameters(), lr=lr), LoopSettings(1, updates=steps, counter=None),
              progress=False)

    qbn.train()
    value = float("nan")
    bar = tqdm(range(rounds), desc=f"refine {qbn.role} codebook", disable=not progress)
    for r in bar:
        value = _lloyd_round(qbn, x, codes, fit)
        bar.set_postfix(mse=f"{value:.3g}")
        if logger is not None:
            logger.log_scalar(f"qbn/{key}/refine_mse", value, step=r)
    qbn.eval()
    return value


def _check_refinable(qbn: QBN, rounds: int, steps: int) -> None:
    """Refuses what :func:`refine_codebook` cannot refine: another kind, too wide a code, bad counts."""
    _require_trained_kind(qbn)
    if qbn.code_width > MAX_LISTED_CODE_WIDTH:
        raise ValueError(f"refine_codebook lists all 3**{qbn.code_width} codes of the {qbn.role} quantizer; "
                         f"it is meant for code widths up to {MAX_LISTED_CODE_WIDTH} (AQ), not {qbn.code_width}")
    if not isinstance(rounds, int) or rounds < 1 or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"rounds and steps must be positive ints, got {rounds!r} and {steps!r}")


def _lloyd_round(qbn: QBN, x: torch.Tensor, codes: torch.Tensor, fit) -> float:
    """One round of :func:`refine_codebook`: the decoder fitted to the samples' codes, then the encoder
    to their nearest codes; returns the reconstruction MSE after it."""
    with torch.no_grad():
        code = torch.cat([qbn.encode(c) for c in x.split(4096)])
    fit(qbn.decoder, code, x)
    with torch.no_grad():
        book = qbn.decode(codes)
        nearest = codes[torch.cat([torch.cdist(c, book).argmin(-1) for c in x.split(4096)])]
    fit(qbn.encoder, x, nearest)
    return _reconstruction_mse(qbn, x)


class _RegressionRecipe(Recipe):
    """``module(inputs[i])`` regressed on ``targets[i]`` (squared error), minibatches ``i`` drawn with replacement."""

    name = "qbn/refine"

    def __init__(self, module, inputs: torch.Tensor, targets: torch.Tensor, batch_size: int,
                 generator: torch.Generator):
        self.module, self.inputs, self.targets = module, inputs, targets
        self.batch_size, self.generator = batch_size, generator

    def loss(self, data, iteration: int, update: int) -> torch.Tensor:
        i = torch.randint(self.inputs.shape[0], (self.batch_size,), generator=self.generator).to(self.inputs.device)
        return torch.nn.functional.mse_loss(self.module(self.inputs[i]), self.targets[i])
