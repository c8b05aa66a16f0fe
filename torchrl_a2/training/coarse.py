"""Coarse codes learned in the closed loop: a quantized DOB-net whose codes repeat.

Fitted near-lossless quantizers keep the net's quality but give every step a new code, so the
extracted machine has no structure to show. Coarse quantizers inserted after training break the
loop (docs/reproduction.md). This recipe makes the net learn to work through a small code budget:

1. OQ (observation) and HQ (GRU state) are QBNs of ``observation_code`` and ``hidden_code`` ternary
   units, pretrained on the closed loop of the net with AQ only.
2. Backpropagation through the dynamics (the loss of :mod:`~torchrl_a2.training.backprop`) with the
   quantizers in the loop, from fine to coarse: the signal the net reads is
   ``x + alpha (Q(x) - x)``, ``alpha`` ramped from 0 to 1 over ``ramp`` iterations, then held at 1.
   Gradients pass the quantizers straight through (identity), so the net learns from the task;
   the quantizers learn from their reconstruction loss on the states the net now visits.

At ``alpha = 1`` the training step is exactly :class:`~torchrl_a2.modules.quantized.QuantizedDOBNet`'s
step, which is what is evaluated and saved. The code budget (``observation_code``,
``hidden_code``) is the recipe's dial: fewer units, fewer distinct codes, a smaller machine, and a
higher regulation error.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from torchrl_a2.core.devices import resolve_device
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.modules import DOBNet, hidden_quantizer, observation_quantizer
from torchrl_a2.modules.quantization import Quantizer
from torchrl_a2.modules.quantized import QuantizedDOBNet
from torchrl_a2.presets import check_int_options
from torchrl_a2.training.backprop import closed_loop_norms, regulation_loss
from torchrl_a2.training.common import ResumableState, evaluation_metrics, isolated_rng, make_logger, require_lr_range
from torchrl_a2.training.loop import CosineSchedule, LoopSettings, Recipe, train

__all__ = ["CoarseCodeConfig", "train_coarse_codes"]


@dataclass(frozen=True)
class CoarseCodeConfig:
    """Recipe of :func:`train_coarse_codes`.

    Args:
        observation_code, hidden_code: ternary units of OQ and HQ (the code budget).
        observation_cells, hidden_cells: encoder widths of OQ and HQ (decoders mirror them).
        pretrain_episodes, pretrain_steps: closed-loop episodes recorded, and Adam steps (batch 512),
            to pretrain OQ and HQ before the loop.
        iterations, ramp: backprop iterations, and those over which ``alpha`` rises from 0 to 1.
        episodes: episodes per iteration.
        lr, lr_min: cosine learning-rate schedule of the net and the quantizers.
        reconstruction_weight: weight of the quantizers' reconstruction loss.
        window, temperature: the regulation window and the soft maximum's temperature of the loss.
        eval_every, eval_episodes, eval_seed: periodic evaluation of the quantized policy.
        checkpoint_every: iterations between resumable states.
        seed: seeds the quantizers' initialisation, the pretraining data and the episodes.

    Examples:
        >>> CoarseCodeConfig(hidden_code=24).hidden_code
        24
        >>> CoarseCodeConfig(hidden_code=0)
        Traceback (most recent call last):
        ...
        ValueError: coarse.hidden_code must be a positive int, got 0
    """

    observation_code: int = 12
    hidden_code: int = 24
    observation_cells: tuple = (64,)
    hidden_cells: tuple = (128,)
    pretrain_episodes: int = 200
    pretrain_steps: int = 3000
    iterations: int = 400
    ramp: int = 200
    episodes: int = 96
    lr: float = 2e-4
    lr_min: float = 1e-5
    reconstruction_weight: float = 10.0
    window: tuple = (150, 200)
    temperature: float = 0.05
    eval_every: int = 50
    eval_episodes: int = 200
    eval_seed: int = 10_000
    checkpoint_every: int = 25
    seed: int = 0

    def __post_init__(self):
        check_int_options(self, "coarse", positive=("observation_code", "hidden_code", "pretrain_episodes", "iterations",
                                                    "episodes", "eval_every", "eval_episodes", "checkpoint_every"),
                          non_negative=("pretrain_steps", "ramp"))
        require_lr_range(self, "coarse.")
        if not 0 <= self.window[0] <= self.window[1]:
            raise ValueError(f"coarse.window must satisfy 0 <= start <= stop, got {self.window}")
        object.__setattr__(self, "observation_cells", tuple(int(c) for c in self.observation_cells))
        object.__setattr__(self, "hidden_cells", tuple(int(c) for c in self.hidden_cells))
        object.__setattr__(self, "window", tuple(int(c) for c in self.window))
        for code, cells in (("observation_code", "observation_cells"), ("hidden_code", "hidden_cells")):
            width = getattr(self, cells)[-1] if getattr(self, cells) else None
            if width is not None and getattr(self, code) > width:
                raise ValueError(f"coarse.{code} ({getattr(self, code)}) exceeds the {width} units of "
                                 f"coarse.{cells}' last layer, which the code layer reads")


class _LoopStep:
    """The quantized step with ``alpha``-blended, straight-through quantizers (``alpha = 1``: the
    :class:`QuantizedDOBNet` step), collecting the quantizers' reconstruction errors."""

    def __init__(self, qnet: QuantizedDOBNet):
        self.qnet, self.alpha, self.errors = qnet, 1.0, []
        net = qnet.net
        self.gru, self.input, self.head = net.observer.gru, net.input_module.module, net.head.module

    @staticmethod
    def _through(x: torch.Tensor, quantized: torch.Tensor, alpha: float) -> torch.Tensor:
        return x + alpha * (quantized - x).detach()

    def __call__(self, observation, prev_action, state):
        oq, aq, hq = self.qnet.oq, self.qnet.aq, self.qnet.hq
        obs = observation.detach()
        self.errors.append(((oq(obs)[0] - obs) ** 2).mean())
        x = self.input(self._through(observation, oq(observation)[0], self.alpha), prev_action)
        batch, width = observation.shape[0], self.gru.hidden_size
        h0 = observation.new_zeros(batch, 1, width) if state is None else state
        _, hn = self.gru(x.unsqueeze(1), h0.transpose(0, 1).contiguous())
        hn = hn.transpose(0, 1).flatten(-2)
        h = hn.detach()
        self.errors.append(((hq(h)[0] - h) ** 2).mean())
        h = self._through(hn, hq(hn)[0], self.alpha).view(batch, 1, width)
        action = self.head(h[:, -1])
        return self._through(action, aq(action)[0], 1.0), h


def _closed_loop_samples(qnet: QuantizedDOBNet, episodes: int, seed: int, platform: PlatformConfig, device=None):
    """Observations and GRU states ``[episodes * steps, .]`` of ``qnet``'s closed loop (no gradient), on ``device``."""
    env = DisturbedPlatformEnv(episodes, platform, device=device, seed=seed)
    td = env.reset()
    observations, states = [], []
    gru = qnet.net.observer.gru

    def record(module, args, out):  # returns None: a forward hook's return value would replace the output
        observations.append(args[0][:, 0, :6].detach())
        states.append(out[1].transpose(0, 1).flatten(-2).detach())
    hook = gru.register_forward_hook(record)
    try:
        with torch.no_grad():
            closed_loop_norms(qnet.step, td["observation"], env.disturbance_params, platform)
    finally:
        hook.remove()
    scale = qnet.net.config.observation_scale
    return torch.cat(observations) * scale, torch.cat(states)


class _PretrainRecipe(Recipe):
    """A quantizer's reconstruction of batches of 512 rows of ``data`` (drawn on the CPU generator)."""

    name = "pretrain"

    def __init__(self, quantizer: Quantizer, data: torch.Tensor, generator: torch.Generator):
        self.quantizer, self.data, self.generator, self.last = quantizer, data, generator, float("nan")

    def loss(self, data, iteration: int, update: int) -> torch.Tensor:
        batch = self.data[torch.randint(len(self.data), (512,), generator=self.generator).to(self.data.device)]
        return ((self.quantizer(batch)[0] - batch) ** 2).mean()

    def record(self, data, iteration, losses, metrics) -> dict:
        self.last = losses[-1]
        return super().record(data, iteration, losses, metrics)


def _pretrain(quantizer: Quantizer, data: torch.Tensor, steps: int, lr: float, generator: torch.Generator) -> float:
    """Fits ``quantizer`` to ``data`` by ``steps`` Adam steps; returns the last step's loss (NaN if none)."""
    optimizer = torch.optim.Adam(quantizer.parameters(), lr=lr)
    recipe = _PretrainRecipe(quantizer, data, generator)
    if steps:  # LoopSettings needs an iteration at least
        train(recipe, quantizer, optimizer, LoopSettings(steps, counter=None), progress=False)
    return recipe.last


def _pretraining(net: DOBNet, oq: Quantizer, hq: Quantizer, action_quantizer: Quantizer, config: CoarseCodeConfig,
                 platform: PlatformConfig, device) -> dict:
    """Pretrains OQ and HQ on the closed loop of ``net`` with AQ only; returns the run's first record."""
    generator = torch.Generator().manual_seed(config.seed)
    observations, states = _closed_loop_samples(QuantizedDOBNet(net, None, action_quantizer, None),
                                                config.pretrain_episodes, config.seed + 3, platform, device)
    return {"iteration": 0, "pretrain_observation_mse": _pretrain(oq, observations, config.pretrain_steps, 1e-3,
                                                                  generator),
            "pretrain_hidden_mse": _pretrain(hq, states, config.pretrain_steps, 1e-3, generator)}


class _CoarseRecipe(Recipe):
    """Backpropagation through the closed loop with ``alpha``-blended quantizers: the task loss plus
    the quantizers' reconstruction; the record's ``loss`` is the task's."""

    def __init__(self, qnet: QuantizedDOBNet, config: CoarseCodeConfig, platform: PlatformConfig, name: str,
                 device: torch.device):
        self.qnet, self.config, self.platform, self.name, self.device = qnet, config, platform, name, device
        self.env = DisturbedPlatformEnv(config.episodes, platform, device=device, seed=config.seed + 2)
        self.step = _LoopStep(qnet)

    def collect(self, iteration: int):
        self.step.alpha = min(1.0, iteration / self.config.ramp) if self.config.ramp else 1.0
        return self.env.reset()

    def loss(self, td, iteration: int, update: int) -> torch.Tensor:
        cfg, (lo, hi) = self.config, self.config.window
        self.step.errors = []
        norms = closed_loop_norms(self.step, td["observation"], self.env.disturbance_params, self.platform)
        self.window = norms[:, lo:hi + 1]
        self.task = regulation_loss(norms, cfg.window, cfg.temperature)
        self.reconstruction = torch.stack(self.step.errors).mean()
        return self.task + cfg.reconstruction_weight * self.reconstruction

    def record(self, td, iteration, losses, metrics) -> dict:
        return {"alpha": self.step.alpha, "loss": self.task.item(), "reconstruction": self.reconstruction.item(),
                "train_R": self.window.max(1).values.mean().item()}

    def log_step(self, record: dict, iteration: int) -> int:
        return (iteration + 1) * self.config.episodes * self.platform.max_steps  # frames simulated

    def evaluate(self) -> dict:
        return evaluation_metrics(self.qnet.policy, self.platform, self.config.eval_episodes, self.config.eval_seed,
                                  self.device)

    def postfix(self, record: dict, summary: dict) -> dict:
        return {"alpha": f"{self.step.alpha:.2f}", "R": f"{summary.get('eval_R', float('nan')):.3f}"}

    def state_dict(self) -> dict:
        return {"env_rng": self.env._generator.get_state()}

    def load_state_dict(self, payload: dict) -> None:
        self.env._generator.set_state(payload["env_rng"])


@isolated_rng
def train_coarse_codes(net: DOBNet, action_quantizer: Quantizer, run_dir, config: CoarseCodeConfig | None = None,
                       platform: PlatformConfig | None = None, logger: str | None = "csv", progress: bool = True,
                       resume: bool = True, name: str = "coarse", device=None) -> tuple[QuantizedDOBNet, dict]:
    """Trains ``net`` (in place) with coarse OQ and HQ learned in the loop; AQ stays fixed.

    Returns the fully quantized net and the last evaluation summary. The state is saved every
    ``checkpoint_every`` iterations under ``run_dir`` and resumed.

    Args:
        device: where the env and the nets live (``cpu``, ``auto``, ``cuda[:N]``); CPU results are
            unchanged. ``net`` and ``action_quantizer`` are moved there in place; OQ and HQ are
            initialised on the CPU (the same weights on every device), then moved.

    Examples:
        >>> import tempfile
        >>> from torchrl_a2.modules import DOBNetConfig, action_quantizer
        >>> net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
        >>> cfg = CoarseCodeConfig(observation_code=3, hidden_code=4, pretrain_episodes=2, pretrain_steps=2,
        ...                        iterations=2, ramp=1, episodes=2, eval_episodes=2, eval_every=2)
        >>> qnet, out = train_coarse_codes(net, action_quantizer(seed=0), tempfile.mkdtemp(), cfg, logger=None,
        ...                                progress=False)
        >>> qnet.hq.code_width, "eval_R" in out
        (4, True)
    """
    device = resolve_device(device)
    config = config if config is not None else CoarseCodeConfig()
    platform = platform if platform is not None else PlatformConfig()
    if config.hidden_code > net.config.hidden_size:
        raise ValueError(f"coarse.hidden_code ({config.hidden_code}) exceeds the {net.config.hidden_size} GRU units "
                         "it quantizes")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    for p in action_quantizer.parameters():
        p.requires_grad_(False)
    oq = observation_quantizer(6, config.observation_code, config.observation_cells, config.observation_cells[::-1],
                               seed=config.seed)
    hq = hidden_quantizer(net.config.hidden_size, config.hidden_code, config.hidden_cells, config.hidden_cells[::-1],
                          seed=config.seed + 1)
    qnet = QuantizedDOBNet(net, oq, action_quantizer, hq).to(device)  # net and quantizers, in place
    quantizer_params = list(oq.parameters()) + list(hq.parameters())
    net_params = [p for n, p in net.named_parameters()
                  if p.requires_grad and n.split(".")[0] in ("input_module", "observer", "head")]
    optimizer = torch.optim.Adam(net_params + quantizer_params, lr=config.lr)
    state = ResumableState(run_dir / f"{name}_state.pt", f"{name}_state",
                           {name: asdict(config), "net": net.config.to_dict(), "platform": platform.to_dict()},
                           device)
    recipe = _CoarseRecipe(qnet, config, platform, name, device)
    # A resumed run has its own history (the pretraining's record first) and pretrains nothing.
    history = [] if resume and state.exists() else [_pretraining(net, oq, hq, action_quantizer, config, platform,
                                                                 device)]
    settings = LoopSettings(config.iterations, grad_clip=1.0, eval_every=config.eval_every,
                            checkpoint_every=config.checkpoint_every)
    # Clipped apart: the reconstruction gradient must not crowd out the task's.
    result = train(recipe, qnet, optimizer, settings, clip_groups=[net_params, quantizer_params],
                   schedule=CosineSchedule(config.lr, config.lr_min, config.iterations), state=state, resume=resume,
                   logger=make_logger(logger, run_dir / "logs", name), progress=progress, history=history)
    return qnet, result.summary
