"""Quantized bottleneck networks (QBN): Tanh*, ternary rounding, the OQ / AQ / HQ autoencoders.

A QBN is an autoencoder whose code layer is ``Tanh*`` followed by rounding to ``{-1, 0, 1}``
(Koul et al. 2018; A² step two). Gradients cross the rounding by the straight-through estimator,
so a QBN inserted into a policy can be finetuned with the policy's own RL loss.

Pieces:

- :func:`tanh_star` / :class:`TanhStar`: ``1.5 tanh(x) + 0.5 tanh(-3x)``, flat near 0 so that the
  middle code value ``0`` is reachable and stable.
- :func:`ternary_round` / :class:`TernaryQuantize`: round to ``{-1, 0, 1}``, identity gradient.
- :class:`QBN`: ``encode(x) -> code``, ``decode(code) -> recon``, ``forward(x) -> (recon, code)``.
- :func:`observation_quantizer`, :func:`action_quantizer`, :func:`hidden_quantizer`: the paper's
  shapes (OQ, AQ, HQ) with configurable widths.
- :class:`BalancedTernaryQuantizer`: a fitted linear quantizer (principal axes, balanced-ternary digits)
  with the QBN interface: near-lossless codes for OQ and HQ.
- :class:`QuantizerModule`: the TensorDict wrapper (reads a key, writes the reconstruction and the
  code).

The hidden-state quantizer is not a plain wrapper: it must sit inside the recurrence. See
:class:`QuantizedRNNModule`, which owns an RNN module (``GRUModule`` / ``LSTMModule``) and an HQ.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey, expand_as_right
from torch import nn
from torchrl.modules import GRUModule, LSTMModule

from torchrl_a2.keys import ACTION_CODE, HIDDEN_CODE, OBSERVATION_CODE

__all__ = [
    "tanh_star",
    "TanhStar",
    "ternary_round",
    "TernaryQuantize",
    "Quantizer",
    "QBN",
    "observation_quantizer",
    "action_quantizer",
    "hidden_quantizer",
    "BalancedTernaryQuantizer",
    "QuantizerModule",
    "QuantizedRNNModule",
    "DEFAULT_CODE_KEYS",
    "save_quantizer",
    "load_quantizer",
]

#: Code key written for each quantizer role (one vocabulary across the package, docs/guide.md).
DEFAULT_CODE_KEYS = {"observation": OBSERVATION_CODE, "action": ACTION_CODE, "hidden": HIDDEN_CODE}


# --- building blocks ---------------------------------------------------------------------------
def tanh_star(x: torch.Tensor) -> torch.Tensor:
    """``Tanh*(x) = 1.5 tanh(x) + 0.5 tanh(-3x)``: odd, increasing, in ``(-1, 1)``, flat at 0.

    Its slope at 0 is zero, so rounding its output to ``{-1, 0, 1}`` gives the ``0`` code a
    basin of its own (a plain tanh makes ``0`` a knife edge).

    Examples:
        >>> tanh_star(torch.tensor([0.0])).item()
        0.0
        >>> bool(tanh_star(torch.tensor([10.0])).sub(1).abs() < 1e-6)
        True
    """
    return 1.5 * torch.tanh(x) + 0.5 * torch.tanh(-3.0 * x)


class TanhStar(nn.Module):
    """Module form of :func:`tanh_star`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return tanh_star(x)


def ternary_round(x: torch.Tensor) -> torch.Tensor:
    """Rounds to ``{-1, 0, 1}`` in the forward pass; the gradient passes unchanged (straight through).

    Examples:
        >>> x = torch.tensor([-0.9, -0.2, 0.3, 0.7], requires_grad=True)
        >>> y = ternary_round(x)
        >>> y.tolist()
        [-1.0, 0.0, 0.0, 1.0]
        >>> y.sum().backward(); x.grad.tolist()
        [1.0, 1.0, 1.0, 1.0]
    """
    # + 0.0 turns rounded negative zeros into plain zeros (clean codes for hashing/analysis).
    hard = torch.round(x.detach()).clamp(-1.0, 1.0) + 0.0
    return x + (hard - x).detach()


class TernaryQuantize(nn.Module):
    """Module form of :func:`ternary_round`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ternary_round(x)


# --- the autoencoder -----------------------------------------------------------------------------
def _mlp(widths: Sequence[int]) -> list[nn.Module]:
    """Linear layers along ``widths`` with tanh between them (no activation after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        if i:
            layers.append(nn.Tanh())
        layers.append(nn.Linear(a, b))
    return layers


def _require_positive_int(name: str, value) -> None:
    if not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


class _Bound(nn.Module):
    def __init__(self, bound: float):
        super().__init__()
        self.bound = float(bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bound * torch.tanh(x)

    def extra_repr(self) -> str:
        return f"bound={self.bound}"


class Quantizer(nn.Module):
    """Base of the quantizers OQ, AQ and HQ: ``x [..., in_features] -> code [..., code_width]`` with
    values in ``{-1, 0, 1}``, and back to a reconstruction.

    Subclasses implement :meth:`encode`, :meth:`decode`, :meth:`forward` (``(reconstruction, code)``,
    with the gradient a policy trains through) and :meth:`to_config` (``kind`` included), and set
    :attr:`kind`. :meth:`Quantizer.from_config` rebuilds any kind; :func:`save_quantizer` and
    :func:`load_quantizer` write and read one as a checkpoint.

    Args:
        in_features: width of the quantized vector.
        code_width: number of ternary code units.
        role: ``"observation"``, ``"action"``, ``"hidden"`` or ``"generic"``; names the default
            code key and is kept in the config so a checkpoint can be rebuilt.
    """

    roles = ("observation", "action", "hidden", "generic")
    kind = ""
    _kinds: dict = {}

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.kind:
            Quantizer._kinds[cls.kind] = cls

    def __init__(self, in_features: int, code_width: int, role: str = "generic"):
        super().__init__()
        _require_positive_int("in_features", in_features)
        _require_positive_int("code_width", code_width)
        self._check_role(role)
        self.in_features, self.code_width, self.role = in_features, code_width, role

    @classmethod
    def _check_role(cls, role: str) -> None:
        if role not in cls.roles:
            raise ValueError(f"role must be one of {cls.roles}, got {role!r}")

    def _check(self, x: torch.Tensor, width: int, what: str) -> None:
        if x.shape[-1] != width:
            raise ValueError(f"{self.role} quantizer expects {what} of width {width}, got shape {tuple(x.shape)}")

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Ternary code ``[..., code_width]`` of ``x [..., in_features]``."""
        raise NotImplementedError

    def decode(self, code: torch.Tensor) -> torch.Tensor:
        """Reconstruction ``[..., in_features]`` of a code ``[..., code_width]``."""
        raise NotImplementedError

    def to_config(self) -> dict:
        raise NotImplementedError

    @staticmethod
    def from_config(config: dict, seed: int | None = None) -> "Quantizer":
        """Rebuilds a quantizer of any kind from its :meth:`to_config` (load the state dict after).

        Examples:
            >>> Quantizer.from_config(QBN(3, 4, seed=0).to_config()).code_width
            4
        """
        kind = config.get("kind", "qbn")  # QBN configs written before kinds existed have none
        if kind not in Quantizer._kinds:
            raise ValueError(f"unknown quantizer kind {kind!r}; expected one of {sorted(Quantizer._kinds)}")
        return Quantizer._kinds[kind].from_config(config, seed=seed)

    def extra_repr(self) -> str:
        return f"role={self.role!r}, in_features={self.in_features}, code_width={self.code_width}"


class QBN(Quantizer):
    """A quantized bottleneck autoencoder: ``x -> [encoder] -> Tanh* -> round -> code -> [decoder] -> x̂``.

    Layers: ``Linear(in, c_1), tanh, ..., Linear(c_k, code_width), Tanh*, round`` for the encoder
    (``c = encoder_cells``), then ``Linear(code_width, d_1), tanh, ..., Linear(d_m, in)`` for the
    decoder (``d = decoder_cells``), then ``output_bound * tanh`` when ``output_bound`` is set
    (``1.0`` gives a plain final tanh). Codes are float tensors with values in ``{-1, 0, 1}``.

    Args:
        in_features: width of the quantized vector.
        code_width: number of ternary code units (``3**code_width`` possible codes).
        encoder_cells: hidden widths of the encoder.
        decoder_cells: hidden widths of the decoder.
        output_bound: bound of the decoder output (``None``: linear output).
        role: ``"observation"``, ``"action"``, ``"hidden"`` or ``"generic"``; names the default
            code key and is kept in the config so a checkpoint can be rebuilt.
        seed: seeds the initialisation (the global RNG is left untouched).

    Examples:
        >>> qbn = QBN(3, 4, encoder_cells=(8,), decoder_cells=(8,), output_bound=2.0, seed=0)
        >>> recon, code = qbn(torch.randn(5, 3))
        >>> recon.shape, code.shape, set(code.unique().tolist()) <= {-1.0, 0.0, 1.0}
        (torch.Size([5, 3]), torch.Size([5, 4]), True)
        >>> QBN.from_config(qbn.to_config()).code_width
        4
    """

    kind = "qbn"

    def __init__(self, in_features: int, code_width: int, encoder_cells: Sequence[int] = (16,),
                 decoder_cells: Sequence[int] = (16,), output_bound: float | None = None,
                 role: str = "generic", seed: int | None = None):
        super().__init__(in_features, code_width, role)
        encoder_cells, decoder_cells = tuple(int(c) for c in encoder_cells), tuple(int(c) for c in decoder_cells)
        if any(c < 1 for c in encoder_cells + decoder_cells):
            raise ValueError(f"layer widths must be positive, got {encoder_cells} / {decoder_cells}")
        if output_bound is not None and not 0 < output_bound < float("inf"):
            raise ValueError(f"output_bound must be a finite number > 0 or None, got {output_bound!r}")
        self.encoder_cells, self.decoder_cells = encoder_cells, decoder_cells
        self.output_bound = None if output_bound is None else float(output_bound)
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            self.encoder = nn.Sequential(*_mlp((in_features, *encoder_cells, code_width)), TanhStar())
            decoder = _mlp((code_width, *decoder_cells, in_features))
            if self.output_bound is not None:
                decoder.append(_Bound(self.output_bound))
            self.decoder = nn.Sequential(*decoder)
        self.quantize = TernaryQuantize()

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Ternary code ``[..., code_width]`` of ``x [..., in_features]``."""
        self._check(x, self.in_features, "inputs")
        return self.quantize(self.encoder(x))

    def decode(self, code: torch.Tensor) -> torch.Tensor:
        """Reconstruction ``[..., in_features]`` of a code ``[..., code_width]``."""
        self._check(code, self.code_width, "codes")
        return self.decoder(code)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        code = self.encode(x)
        return self.decode(code), code

    @torch.no_grad()
    def fold_standardization(self, mean: torch.Tensor, std: torch.Tensor, inverse: bool = False) -> None:
        """Makes a QBN trained on ``(x - mean) / std`` read raw ``x`` (and, unbounded, write raw ``x``).

        The input scaling goes into the first Linear layer. The inverse scaling goes into the last
        Linear layer only when the output is unbounded: a bounded output (AQ, HQ) was trained on
        raw targets. The shape and config are unchanged. ``inverse=True`` undoes the fold (the QBN
        then reads standardized values again), so that training can continue in those units.

        Examples:
            >>> qbn = QBN(2, 3, seed=0)
            >>> z = torch.tensor([[0.5, -1.0]])
            >>> before = qbn(z)[0]
            >>> qbn.fold_standardization(torch.tensor([1.0, 2.0]), torch.tensor([2.0, 4.0]))
            >>> torch.allclose(qbn(z * torch.tensor([2.0, 4.0]) + torch.tensor([1.0, 2.0]))[0],
            ...                before * torch.tensor([2.0, 4.0]) + torch.tensor([1.0, 2.0]), atol=1e-6)
            True
        """
        mean, std = torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(std, dtype=torch.float32)
        if mean.shape != (self.in_features,) or std.shape != (self.in_features,) or not bool((std > 0).all()):
            raise ValueError(f"mean and std must have shape ({self.in_features},) with std > 0, got "
                             f"{tuple(mean.shape)} / {tuple(std.shape)}")
        first = self.encoder[0]
        last = [m for m in self.decoder if isinstance(m, nn.Linear)][-1] if self.output_bound is None else None
        if inverse:
            first.weight *= std
            first.bias += first.weight @ (mean / std)
            if last is not None:
                last.bias.sub_(mean).div_(std)
                last.weight /= std[:, None]
            return
        first.bias -= first.weight @ (mean / std)
        first.weight /= std
        if last is not None:
            last.weight *= std[:, None]
            last.bias.mul_(std).add_(mean)

    def to_config(self) -> dict:
        """Everything needed to rebuild this QBN (its state dict holds the rest)."""
        return {"in_features": self.in_features, "code_width": self.code_width,
                "encoder_cells": list(self.encoder_cells), "decoder_cells": list(self.decoder_cells),
                "output_bound": self.output_bound, "role": self.role}

    @classmethod
    def from_config(cls, config: dict, seed: int | None = None) -> "QBN":
        """Rebuilds a QBN (fresh weights) from :meth:`to_config`; load the state dict after."""
        if config.get("kind", "qbn") != "qbn":
            raise ValueError(f"a {config.get('kind')!r} quantizer config is no QBN's: use Quantizer.from_config")
        config = {k: v for k, v in config.items() if k != "kind"}
        known = {"in_features", "code_width", "encoder_cells", "decoder_cells", "output_bound", "role"}
        unknown = set(config) - known
        if unknown:
            raise ValueError(f"unknown QBN config entries {sorted(unknown)}; expected {sorted(known)}")
        return cls(**config, seed=seed)


def observation_quantizer(in_features: int = 6, code_width: int = 64, encoder_cells: Sequence[int] = (128, 128),
                          decoder_cells: Sequence[int] = (128,), output_bound: float | None = None,
                          seed: int | None = None) -> QBN:
    """OQ, the paper's AQ shape made wider: 5 linear layers, 4 tanh layers (the third is Tanh*).

    Default layers: ``Linear(6,128) tanh Linear(128,128) tanh Linear(128,64) Tanh* round |
    Linear(64,128) tanh Linear(128,6)``; the output is linear (observations are unbounded).
    The paper chose code width 64 among 32/48/64/128.
    """
    return QBN(in_features, code_width, encoder_cells, decoder_cells, output_bound, "observation", seed)


def action_quantizer(in_features: int = 3, code_width: int = 4, encoder_cells: Sequence[int] = (16, 8),
                     decoder_cells: Sequence[int] = (16,), output_bound: float | None = 2.0,
                     seed: int | None = None) -> QBN:
    """AQ: 5 linear layers, 4 tanh layers (the third is Tanh*), plus a bounded output.

    Default layers: ``Linear(3,16) tanh Linear(16,8) tanh Linear(8,4) Tanh* round |
    Linear(4,16) tanh Linear(16,3) 2·tanh``. The final ``2·tanh`` keeps the decoded action in the
    actuator range ``[-2, 2]`` like the DOB-net head (``output_bound=None`` gives the paper's literal
    linear output). Code width 4 gives ``3**4 = 81`` actions (the paper: 3 too few, 4-5 fine).
    """
    return QBN(in_features, code_width, encoder_cells, decoder_cells, output_bound, "action", seed)


def hidden_quantizer(in_features: int = 128, code_width: int = 64, encoder_cells: Sequence[int] = (128, 96),
                     decoder_cells: Sequence[int] = (96, 128), output_bound: float | None = 1.0,
                     seed: int | None = None) -> QBN:
    """HQ: 6 linear layers, 6 tanh layers (the third is Tanh*, the last is the output tanh).

    Default layers for ``H = in_features``: ``Linear(H,128) tanh Linear(128,96) tanh Linear(96,64)
    Tanh* round | Linear(64,96) tanh Linear(96,128) tanh Linear(128,H) tanh``. The output tanh
    matches the GRU state's range ``(-1, 1)``. For a multi-layer RNN ``in_features`` is
    ``num_layers * H`` (the stacked state is quantized as one vector).
    """
    return QBN(in_features, code_width, encoder_cells, decoder_cells, output_bound, "hidden", seed)


class BalancedTernaryQuantizer(Quantizer):
    """A linear quantizer that writes each principal coordinate of its input in balanced ternary.

    ``encode``: centre, rotate onto the data's principal axes, scale each kept coordinate's range
    onto ``3**b - 1`` uniform steps and write the step index as ``b`` balanced-ternary digits
    (``{-1, 0, 1}``, most significant first). ``decode`` inverts this exactly, so the only error
    is rounding to the grid, plus the variance of the dropped coordinates. :meth:`fit` hands out
    the ``code_width`` digits one at a time, each to the coordinate whose expected error is then
    largest (its variance while it has no digit, then ``step**2 / 12``), as reverse water-filling
    does. A QBN trained by straight-through gradients places its codes far less well (for AQ, 4x
    the MSE of k-means); a closed loop through HQ is sensitive to every 1e-5 of MSE.

    Nothing is trained: the axes, ranges and digit counts come from the data and are stored as
    float64 buffers (kept float64 in use whatever ``.to()`` did to them). ``forward`` returns
    exactly ``decode(code)``, so what the next step receives is a function of the code, and passes
    gradients straight through the whole quantizer (the identity), so a net with it inserted
    finetunes as with a QBN. A sibling of :class:`QBN` under :class:`Quantizer`: insertion,
    checkpoints and extraction take either.

    Args:
        in_features: width of the quantized vector.
        digits: balanced-ternary digits per kept coordinate, largest-variance first (their sum
            is the code width; at most :attr:`max_digits` each).
        role: as for :class:`QBN`.

    Examples:
        >>> data = torch.randn(1000, 3) * torch.tensor([1.0, 0.1, 0.01])
        >>> q = BalancedTernaryQuantizer.fit(data, code_width=12, role="generic")
        >>> q.digits, q.code_width
        ((6, 4, 2), 12)
        >>> recon, code = q(data)
        >>> set(code.unique().tolist()) <= {-1.0, 0.0, 1.0}, bool((recon - data).pow(2).mean() < 1e-4)
        (True, True)
        >>> BalancedTernaryQuantizer.from_config(q.to_config()).digits
        (6, 4, 2)
    """

    kind = "balanced_ternary"
    #: 3**15 steps keep every step index exact in float64 and far below float32 resolution of the input.
    max_digits = 15

    def __init__(self, in_features: int, digits: Sequence[int], role: str = "generic", seed: int | None = None):
        digits = tuple(int(b) for b in digits)
        _require_positive_int("in_features", in_features)
        if not digits or len(digits) > in_features or any(not 1 <= b <= self.max_digits for b in digits):
            raise ValueError(f"digits must list 1 to in_features={in_features} counts in [1, {self.max_digits}], "
                             f"got {digits}")
        super().__init__(in_features, sum(digits), role)
        self.digits = digits
        k = len(digits)
        self.register_buffer("mean", torch.zeros(in_features, dtype=torch.float64))
        self.register_buffer("axes", torch.eye(in_features, k, dtype=torch.float64))  # [in, k], orthonormal columns
        self.register_buffer("low", torch.full((k,), -1.0, dtype=torch.float64))
        self.register_buffer("high", torch.ones(k, dtype=torch.float64))
        # Digit t belongs to coordinate coord[t] with place value 3**place[t] (most significant first).
        coord = torch.repeat_interleave(torch.arange(k), torch.tensor(digits), output_size=sum(digits))  # meta-safe
        place = torch.cat([torch.arange(b - 1, -1, -1) for b in digits])
        self.register_buffer("_coord", coord, persistent=False)
        self.register_buffer("_place_value", torch.pow(3.0, place.double()), persistent=False)
        self.register_buffer("_steps", torch.pow(3.0, torch.tensor(digits, dtype=torch.float64)) - 1, persistent=False)

    @classmethod
    def fit(cls, data: torch.Tensor, code_width: int, role: str = "generic", margin: float = 0.05) -> "BalancedTernaryQuantizer":
        """The quantizer of ``data [N, in_features]`` with ``code_width`` digits.

        Each kept coordinate's grid spans its data range widened by ``margin`` of it on both sides
        (a closed loop strays a little past its recorded states; values beyond are clamped).
        """
        if not isinstance(data, torch.Tensor) or data.dim() != 2 or data.shape[0] < 2:
            raise ValueError(f"data must be a [N >= 2, features] tensor, got "
                             f"{tuple(data.shape) if isinstance(data, torch.Tensor) else type(data).__name__}")
        if not bool(torch.isfinite(data).all()):
            raise ValueError("data holds NaN or infinite values")
        _require_positive_int("code_width", code_width)
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0, got {margin!r}")
        n, width = data.shape
        if code_width > cls.max_digits * width:
            raise ValueError(f"code_width {code_width} is more than {cls.max_digits} digits for each of the "
                             f"{width} features (at most {cls.max_digits * width})")
        x = data.double()
        mean = x.mean(0)
        centred = x - mean
        _, eigvecs = torch.linalg.eigh(centred.T @ centred / n)
        axes = eigvecs.flip(-1)  # largest variance first
        axes = axes * torch.where(axes.sum(0) < 0, -1.0, 1.0)  # a fixed sign per axis: the same data, the same code
        z = centred @ axes
        low, high = z.min(0).values, z.max(0).values
        pad = margin * (high - low) + 1e-12
        low, high = low - pad, high + pad
        variance = z.var(0)
        digits = [0] * width

        def error(i: int) -> float:  # expected squared error of coordinate i with its current digits
            if digits[i] == 0:
                return variance[i].item()
            if digits[i] == cls.max_digits:
                return -1.0
            return ((high[i] - low[i]).item() / (3 ** digits[i] - 1)) ** 2 / 12

        for _ in range(code_width):
            digits[max(range(width), key=error)] += 1
        kept = [i for i in range(width) if digits[i]]
        kept.sort(key=lambda i: -variance[i].item())
        q = cls(width, [digits[i] for i in kept], role)
        q.mean.copy_(mean)
        q.axes.copy_(axes[:, kept])
        q.low.copy_(low[kept])
        q.high.copy_(high[kept])
        return q

    def _grid(self) -> tuple[torch.Tensor, ...]:
        """mean, axes, low, high, place values, steps in float64 (``.float()`` on a parent casts buffers)."""
        return tuple(t.double() for t in (self.mean, self.axes, self.low, self.high, self._place_value, self._steps))

    def _step_index(self, x: torch.Tensor) -> torch.Tensor:
        """The grid step of each kept coordinate ``[..., k]`` (float64 integers) of ``x [..., in_features]``."""
        self._check(x, self.in_features, "inputs")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{self.role} quantizer got NaN or infinite inputs")
        mean, axes, low, high, _, steps = self._grid()
        z = (x.detach().double() - mean) @ axes
        return ((z - low) / (high - low)).clamp(0, 1).mul(steps).round()

    def _digits(self, index: torch.Tensor, dtype) -> torch.Tensor:
        # Step indices are integers below 3**15 < 2**24, exact in float32, and so is every digit
        # floor(i / p) - 3 floor(i / 3p) computed in float32 (checked for every index and place value):
        # twice as fast as float64 and no modulo.
        index = index.float().index_select(-1, self._coord)
        place = self._place_value.float()
        return (torch.floor(index / place) - 3 * torch.floor(index / (3 * place)) - 1).to(dtype)

    def _value(self, index: torch.Tensor, dtype) -> torch.Tensor:
        mean, axes, low, high, _, steps = self._grid()
        z = low + index / steps * (high - low)
        return (z @ axes.T + mean).to(dtype)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Balanced-ternary code ``[..., code_width]`` of ``x [..., in_features]``."""
        return self._digits(self._step_index(x), x.dtype)

    def decode(self, code: torch.Tensor) -> torch.Tensor:
        """Reconstruction ``[..., in_features]`` of a code ``[..., code_width]`` (any ternary code is valid)."""
        self._check(code, self.code_width, "codes")
        weighted = (code.detach().double() + 1) * self._place_value.double()
        index = torch.zeros(*code.shape[:-1], len(self.digits), dtype=torch.float64, device=code.device)
        index.index_add_(-1, self._coord, weighted)
        return self._value(index, code.dtype)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # decode(encode(x)) exactly: the digits' place values sum back to the same integer steps, so
        # the value is read off the steps without summing the code (a third of the quantized net's step)
        index = self._step_index(x)
        return self._value(index, x.dtype) + (x - x.detach()), self._digits(index, x.dtype)

    def to_config(self) -> dict:
        return {"kind": "balanced_ternary", "in_features": self.in_features, "digits": list(self.digits),
                "role": self.role}

    @classmethod
    def from_config(cls, config: dict, seed: int | None = None) -> "BalancedTernaryQuantizer":
        known = {"kind", "in_features", "digits", "role"}
        unknown = set(config) - known
        if unknown:
            raise ValueError(f"unknown BalancedTernaryQuantizer config entries {sorted(unknown)}; expected {sorted(known)}")
        return cls(config["in_features"], config["digits"], config.get("role", "generic"))

    def extra_repr(self) -> str:
        return f"role={self.role!r}, in_features={self.in_features}, code_width={self.code_width}, digits={self.digits}"


# --- TensorDict wrappers -----------------------------------------------------------------------
class QuantizerModule(TensorDictModule):
    """Reads ``in_key``, writes the QBN reconstruction under ``out_key`` and the code under ``code_key``.

    With ``out_key=None`` the reconstruction replaces ``in_key`` in place, so modules downstream
    need no change. :func:`torchrl_a2.modules.graph.insert_quantizers` does that for keys the policy itself
    writes (``action_mean``) and uses ``out_key="<key>_quantized"`` for keys the environment
    provides (``observation``): overwriting an env input would store the reconstruction in the
    rollout and a loss recomputing the policy on it would quantize twice.

    Args:
        qbn: the autoencoder.
        in_key: the key quantized.
        out_key: where the reconstruction goes (default ``in_key``).
        code_key: where the code goes (default from the QBN's role: ``observation_code``,
            ``action_code``, ``hidden_code``; ``<in_key>_code`` for a generic QBN).

    Examples:
        >>> from tensordict import TensorDict
        >>> aq = QuantizerModule(action_quantizer(seed=0), "action")
        >>> td = aq(TensorDict(action=torch.rand(4, 3)))
        >>> td["action_code"].shape, bool(td["action"].abs().max() <= 2)
        (torch.Size([4, 4]), True)
    """

    def __init__(self, qbn: Quantizer, in_key: NestedKey, out_key: NestedKey | None = None,
                 code_key: NestedKey | None = None):
        if not isinstance(qbn, Quantizer):
            raise ValueError(f"QuantizerModule needs a Quantizer (QBN or BalancedTernaryQuantizer), got "
                             f"{type(qbn).__name__}")
        if code_key is None:
            code_key = DEFAULT_CODE_KEYS.get(qbn.role)
            if code_key is None:
                last = in_key if isinstance(in_key, str) else in_key[-1]
                code_key = f"{last}_code"
        super().__init__(qbn, in_keys=[in_key], out_keys=[in_key if out_key is None else out_key, code_key])

    @property
    def qbn(self) -> Quantizer:
        return self.module

    @property
    def code_key(self) -> NestedKey:
        return self.out_keys[1]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        value = tensordict.get(self.in_keys[0], None)
        if value is not None and value.shape[-1] != self.qbn.in_features:
            raise ValueError(f"{self.qbn.role} quantizer (in_features={self.qbn.in_features}) inserted on key "
                             f"{self.in_keys[0]!r} whose last dim is {value.shape[-1]} (shape {tuple(value.shape)})")
        return super().forward(tensordict, *args, **kwargs)


class QuantizedRNNModule(TensorDictModuleBase):
    """A torchrl ``GRUModule`` / ``LSTMModule`` whose hidden state passes through an HQ at every step.

    The quantized state ``HQ(h_t)`` is both what the next step receives (written to
    ``("next", <hidden key>)``) and what the heads read (it replaces the RNN output key: for the
    last layer, output == hidden). For an LSTM only ``h`` is quantized, and the cell state ``c``
    passes through, unless the HQ is twice as wide: it then codes ``h`` and ``c`` together. The code goes to ``code_key`` (``hidden_code``), ``[*B, code_width]``.

    - Sequential mode (collectors, ``env.rollout``): one RNN step (the wrapped module's own
      forward), then HQ.
    - Recurrent mode (``torchrl.modules.set_recurrent_mode(True)``, used by losses over ``[B, T]``
      data): a step-by-step loop with the wrapped RNN's weights, since a fused ``nn.GRU`` over the
      sequence would bypass HQ. ``is_init`` resets the state to zeros, like sequential mode, and
      column 0 starts from the stored state, so the result matches the rollout that produced the
      data.

    Accepted RNNs: torchrl ``GRUModule`` / ``LSTMModule``, unidirectional, any ``num_layers``
    (the stacked state ``[L, H]`` is quantized as one ``L*H`` vector, so ``hq.in_features`` must be
    ``L * H``). Dropout between layers makes recurrent mode differ from the rollout in training mode.

    Examples:
        >>> from tensordict import TensorDict
        >>> gru = GRUModule(input_size=2, hidden_size=8, in_keys=["x", "recurrent_state", "is_init"],
        ...                 out_keys=["y", ("next", "recurrent_state")])
        >>> qrnn = QuantizedRNNModule(gru, hidden_quantizer(8, 6, (8,), (8,), seed=0))
        >>> td = TensorDict(x=torch.randn(3, 2), is_init=torch.ones(3, 1, dtype=torch.bool), batch_size=[3])
        >>> td = qrnn(td)
        >>> td["hidden_code"].shape, bool((td["y"] == td["next", "recurrent_state"][:, -1]).all())
        (torch.Size([3, 6]), True)
    """

    def __init__(self, rnn: GRUModule | LSTMModule, hq: Quantizer, code_key: NestedKey = HIDDEN_CODE):
        super().__init__()
        if not isinstance(rnn, (GRUModule, LSTMModule)):
            raise ValueError(f"QuantizedRNNModule wraps a torchrl GRUModule or LSTMModule, got {type(rnn).__name__}")
        if not isinstance(hq, Quantizer):
            raise ValueError(f"QuantizedRNNModule needs a Quantizer as hidden quantizer, got {type(hq).__name__}")
        net = self._net(rnn)
        if net.bidirectional:
            raise ValueError("QuantizedRNNModule does not support bidirectional RNNs")
        width = net.num_layers * net.hidden_size
        self.is_lstm = isinstance(rnn, LSTMModule)
        # An LSTM's HQ of twice the width codes h and c together: the whole state is then a function of the code.
        self.quantize_cell = self.is_lstm and hq.in_features == 2 * width
        if hq.in_features != width and not self.quantize_cell:
            also = f" (or 2 * {width} = {2 * width} to quantize the cell state too)" if self.is_lstm else ""
            raise ValueError(f"hidden quantizer has in_features={hq.in_features} but the RNN state "
                             f"{rnn.out_keys[1]!r} has num_layers * hidden_size = {net.num_layers} * "
                             f"{net.hidden_size} = {width}{also}")
        self.rnn, self.hq = rnn, hq
        self.in_keys = list(rnn.in_keys)
        self.out_keys = list(rnn.out_keys) + [code_key]

    @staticmethod
    def _net(rnn) -> nn.RNNBase:
        return rnn.lstm if isinstance(rnn, LSTMModule) else rnn.gru

    @property
    def code_key(self) -> NestedKey:
        return self.out_keys[-1]

    @property
    def recurrent_mode(self) -> bool:
        return self.rnn.recurrent_mode

    def _quantize(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``h [..., L, H]`` -> (reconstruction [..., L, H], code [..., E])."""
        recon, code = self.hq(h.flatten(-2))
        return recon.unflatten(-1, h.shape[-2:]), code

    def _quantize_both(self, h: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """An LSTM's ``h, c [..., L, H]`` coded as one vector: (h, c reconstructed, the code)."""
        recon, code = self.hq(torch.cat([h.flatten(-2), c.flatten(-2)], -1))
        h_part, c_part = recon.chunk(2, -1)
        return h_part.unflatten(-1, h.shape[-2:]), c_part.unflatten(-1, c.shape[-2:]), code

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.recurrent_mode:
            return self._forward_sequence(tensordict)
        # Sequential mode is the same loop as recurrent mode, one step long: one implementation of
        # the quantized step serves rollouts, losses and the tensor API.
        stepped = self._forward_sequence(tensordict.unsqueeze(-1))
        for key in self.out_keys:
            tensordict.set(key, stepped.get(key).squeeze(tensordict.ndim))
        return tensordict

    def run_sequence(self, x: torch.Tensor, hidden: torch.Tensor | tuple[torch.Tensor, torch.Tensor] | None = None,
                     is_init: torch.Tensor | None = None):
        """Tensor API of recurrent mode: ``x [B, T, in]`` from ``hidden [B, L, H]`` (LSTM: ``(h, c)``).

        ``is_init [B, T]`` (bool) resets the state to zeros before that step. Returns
        ``(outputs [B, T, H], hidden [B, T, L, H], codes [B, T, E])`` and, for an LSTM, the cell
        states ``[B, T, L, H]`` as a fourth element.
        """
        net = self._net(self.rnn)
        batch, steps = x.shape[:2]
        zeros = x.new_zeros(batch, net.num_layers, net.hidden_size)
        if self.is_lstm:
            h, c = (zeros, zeros) if hidden is None else hidden
        else:
            h, c = (zeros if hidden is None else hidden), None
        outs, hs, cs, codes = [], [], [], []
        for t in range(steps):
            if is_init is not None:
                reset = expand_as_right(is_init[:, t], h)
                h = torch.where(reset, torch.zeros_like(h), h)
                c = None if c is None else torch.where(reset, torch.zeros_like(c), c)
            # [B, L, H] <-> [L, B, H]: the layout nn.GRU / nn.LSTM expect, as GRUModule does.
            state = h.transpose(0, 1).contiguous()
            if self.is_lstm:
                _, (h_new, c_new) = net(x[:, t:t + 1], (state, c.transpose(0, 1).contiguous()))
                c = c_new.transpose(0, 1)
            else:
                _, h_new = net(x[:, t:t + 1], state)
            if self.quantize_cell:
                h, c, code = self._quantize_both(h_new.transpose(0, 1), c)
            else:
                h, code = self._quantize(h_new.transpose(0, 1))
            if self.is_lstm:
                cs.append(c)
            outs.append(h[:, -1])
            hs.append(h)
            codes.append(code)
        result = (torch.stack(outs, 1), torch.stack(hs, 1), torch.stack(codes, 1))
        return result + (torch.stack(cs, 1),) if self.is_lstm else result

    def _forward_sequence(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.ndim == 0:
            raise ValueError("QuantizedRNNModule in recurrent mode needs a tensordict with a time dim")
        shape = tensordict.shape
        # Time is the last batch dim; fold the others into one leading dim (as GRUModule does).
        if tensordict.ndim == 1:
            td = tensordict.unsqueeze(0)
        elif tensordict.ndim == 2:
            td = tensordict
        else:
            td = tensordict.reshape(-1, shape[-1])
        keys = self.rnn.in_keys
        x = td.get(keys[0])
        is_init = td.get("is_init").squeeze(-1) if "is_init" in td.keys() else None
        stored = [td.get(k, None) for k in keys[1:3 if self.is_lstm else 2]]
        if any(s is None for s in stored):
            hidden = None
        else:
            hidden = tuple(s[:, 0] for s in stored) if self.is_lstm else stored[0][:, 0]
        result = self.run_sequence(x, hidden, is_init)
        out_keys = self.rnn.out_keys
        td.set(out_keys[0], result[0])
        td.set(out_keys[1], result[1])
        if self.is_lstm:
            td.set(out_keys[2], result[3])
        td.set(self.code_key, result[2])
        if td is not tensordict:
            tensordict.update(td.reshape(shape))
        return tensordict

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(\n    rnn={self.rnn},\n    hq={self.hq},\n    in_keys={self.in_keys},"
                f"\n    out_keys={self.out_keys})")


# --- files -------------------------------------------------------------------------------------
def save_quantizer(path, quantizer: Quantizer, **extra) -> None:
    """Writes ``quantizer`` (config and weights, any kind) as a checkpoint, atomically; ``extra``
    (e.g. ``train_mse``) is stored alongside."""
    from torchrl_a2.core.checkpoint import save_checkpoint

    save_checkpoint(path, "qbn", quantizer.to_config(), {"state_dict": quantizer.state_dict()}, **extra)


def load_quantizer(path, device=None) -> tuple[Quantizer, dict]:
    """Reads :func:`save_quantizer`'s file: ``(quantizer, payload)``, the quantizer on ``device``;
    refuses other kinds of file by name.

    Examples:
        >>> import os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "aq.pt")
        >>> save_quantizer(path, action_quantizer(seed=0), train_mse=0.1)
        >>> q, payload = load_quantizer(path)
        >>> type(q).__name__, q.code_width, payload["train_mse"]
        ('QBN', 4, 0.1)
    """
    from torchrl_a2.core.checkpoint import build_module, load_checkpoint
    from torchrl_a2.core.devices import resolve_device

    device = resolve_device(device)
    payload = load_checkpoint(path, "qbn")
    # Built on the meta device first, its weights' shapes checked against the file's: a size in the
    # config is never allocated before it is checked (a wrong one: CheckpointError naming 'config').
    quantizer = build_module(path, lambda: Quantizer.from_config(payload["config"]), payload["state_dict"], "config")
    return quantizer.to(device), payload
