"""A machine network finetuned on the task itself: PPO on its own closed loop, after imitation.

Imitation brings a :class:`~torchrl_a2.modules.MooreMachineNet` close to the policy, not onto it: on
masked Pendulum it stops near 90% agreement, and the return of the machine alone then swings with
the steps it gets wrong (-237 to -593 between imitation configs, against the policy's -208).
:func:`finetune_on_task` trains it further on the env's own reward with TorchRL's pieces
(``Collector``, ``ClipPPOLoss``, ``GAE``) in the package's one training loop.

The machine acts stochastically while it collects: its action head's scores are a categorical
distribution over each action entry's choices (:class:`ChoiceDistribution`). The state it carried
into each step is stored with the step, so a step's log-probability is a function of that step
alone and needs no unroll through time; the rounding of the new state passes gradients straight
through, as in imitation. A small learning rate matters: one flipped ternary unit changes the
machine's path, and at 1e-4 the first iteration of actor updates (10 epochs of 4 minibatches, 40
steps) took masked Pendulum's machine from -237 to -524 on 96 validation episodes.
The critic reads the observation and the carried state. The weights kept are those whose
deterministic machine returned most on validation episodes (seed + 30,000, disjoint from the
recorded and the held-out ones), the imitated weights included.

Examples:
    >>> from torchrl_a2.envs.memory import MooreTaskEnv
    >>> from torchrl_a2.modules import BalancedTernaryQuantizer
    >>> from torchrl_a2.modules.moore_net import ActionLevels, MooreMachineNet, MooreMachineNetConfig
    >>> env = MooreTaskEnv([[0, 1], [0, 1]], [0, 1], batch_size=8, steps=10, seed=0)  # repeat the symbol seen
    >>> oq = BalancedTernaryQuantizer.fit(torch.eye(2).repeat(4, 1), code_width=2, role="observation")
    >>> _ = torch.manual_seed(0)
    >>> net = MooreMachineNet(oq, ActionLevels("one_hot", n=2), MooreMachineNetConfig(2, (8,), (8,)))
    >>> cfg = TaskFinetuneConfig(iterations=2, lr=1e-3, critic_warmup=0, validate_every=1, validation_episodes=8)
    >>> history = finetune_on_task(net, env, "observation", "action", cfg, max_steps=10, progress=False)
    >>> [sorted(h) for h in history][-1]
    ['kept_weights_of_iteration', 'seconds', 'validation_return']
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import (ProbabilisticTensorDictModule, ProbabilisticTensorDictSequential, TensorDictModule)
from torch import distributions as D
from torch import nn
from torchrl.collectors import Collector
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_a2.modules.moore_net import ActionLevels, MooreMachineNet, MooreMachineNetPolicy
from torchrl_a2.training.common import shutdown_collector
from torchrl_a2.training.loop import LoopSettings, Recipe, train

from .envs import ExplainInputError, policy_env
from .fidelity import mean_return

__all__ = ["TaskFinetuneConfig", "ChoiceDistribution", "finetune_on_task"]


@dataclass(frozen=True)
class TaskFinetuneConfig:
    """PPO on the task after imitation (see the module's docstring); ``iterations=0`` (the default) is off.

    Args:
        iterations: collector batches (each one window of every env of the batch).
        window: steps per env a batch (default: the explanation's ``max_steps``).
        lr: Adam's rate for the machine network (small: see the module's docstring).
        critic_lr: Adam's rate for the critic.
        epochs, minibatches: passes over a batch, and the minibatches of each.
        clip: PPO's clip on the probability ratio.
        gamma, lmbda: GAE's discount and its lambda.
        reward_scale: rewards are multiplied by this before GAE (the critic's targets).
        critic_warmup: the first iterations train the critic alone (the advantages need it).
        critic_cells: the critic MLP's hidden widths.
        max_grad_norm: the gradient-norm clip of each step.
        validate_every: iterations between validations (and the last).
        validation_episodes: validation episodes (rounded up to the env's batch).
    """

    iterations: int = 0
    window: int | None = None
    lr: float = 1e-5
    critic_lr: float = 1e-3
    epochs: int = 4
    minibatches: int = 4
    clip: float = 0.1
    gamma: float = 0.99
    lmbda: float = 0.95
    reward_scale: float = 1.0
    critic_warmup: int = 5
    critic_cells: tuple[int, ...] = (64, 64)
    max_grad_norm: float = 0.5
    validate_every: int = 5
    validation_episodes: int = 256

    def __post_init__(self):
        for name in ("iterations", "critic_warmup"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ExplainInputError(f"finetune.{name} must be an int >= 0, got {v!r}")
        for name in ("epochs", "minibatches", "validate_every", "validation_episodes") + (("window",) if self.window is not None else ()):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ExplainInputError(f"finetune.{name} must be a positive int, got {v!r}")
        for name in ("lr", "critic_lr", "clip", "reward_scale", "max_grad_norm", "gamma", "lmbda"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ExplainInputError(f"finetune.{name} must be a finite number, got {v!r}")
        for name in ("lr", "critic_lr", "clip", "reward_scale", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ExplainInputError(f"finetune.{name} must be > 0, got {getattr(self, name)!r}")
        if not (0 <= self.gamma <= 1 and 0 <= self.lmbda <= 1):
            raise ExplainInputError(f"finetune.gamma and lmbda must be in [0, 1], got {self.gamma} and {self.lmbda}")
        if 0 < self.iterations <= self.critic_warmup:
            raise ExplainInputError(f"finetune.critic_warmup ({self.critic_warmup}) must be below iterations "
                                    f"({self.iterations}): the actor would never be trained")
        cells = tuple(self.critic_cells)
        if any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in cells):
            raise ExplainInputError(f"finetune.critic_cells must be positive ints, got {cells!r}")
        object.__setattr__(self, "critic_cells", cells)

    def to_dict(self) -> dict:
        return asdict(self)


class ChoiceDistribution(D.Distribution):
    """Independent categorical choices per action entry, sampled as the env's actions.

    ``logits [..., entries, choices]``; :meth:`sample` and :attr:`mode` return env actions
    (:meth:`ActionLevels.value`), :meth:`log_prob` reads an env action back to its choices.

    Examples:
        >>> d = ChoiceDistribution(torch.tensor([[[0.0, 9.0, 0.0]]]), ActionLevels.box([-2.0], [2.0], levels=3))
        >>> d.mode.tolist(), round(d.log_prob(torch.tensor([[0.0]])).exp().item(), 3)
        ([[0.0]], 1.0)
    """

    arg_constraints = {}
    has_rsample = False

    def __init__(self, logits: torch.Tensor, actions: ActionLevels):
        self.choices, self.actions = D.Categorical(logits=logits), actions
        super().__init__(batch_shape=logits.shape[:-2], validate_args=False)

    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        return self.actions.value(self.choices.sample(sample_shape))

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return self.choices.log_prob(self.actions.index_of(value)).sum(-1)

    def entropy(self) -> torch.Tensor:
        return self.choices.entropy().sum(-1)

    @property
    def mode(self) -> torch.Tensor:
        return self.actions.value(self.choices.logits.argmax(-1))

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.mode


class _MachineStep(nn.Module):
    """``(observation, is_init, carried state) -> (action scores [..., entries, choices], new state)``."""

    def __init__(self, net: MooreMachineNet):
        super().__init__()
        self.net = net

    def forward(self, observation, is_init, state):
        batch, k = observation.shape[:-1], self.net.state_units
        s = state.reshape(-1, k)
        s = torch.where(is_init.reshape(-1, 1), torch.zeros_like(s), s)  # a new episode starts from zero
        new, _ = self.net.advance(observation.reshape(-1, observation.shape[-1]).to(torch.float32), s)
        logits = self.net.logits(new)
        return logits.reshape(*batch, *logits.shape[1:]), new.reshape(*batch, k)


class _Critic(nn.Module):
    def __init__(self, net: MooreMachineNet, cells):
        super().__init__()
        self.mlp = MLP(in_features=net.observation_size + net.state_units, out_features=1, num_cells=list(cells),
                       activation_class=nn.Tanh)

    def forward(self, observation, is_init, state):
        state = torch.where(is_init.reshape(*state.shape[:-1], 1), torch.zeros_like(state), state)
        return self.mlp(torch.cat([observation.to(torch.float32), state], -1))


def _actor_critic(net: MooreMachineNet, observation_key, action_key, cells):
    state = MooreMachineNetPolicy.state_key
    step = TensorDictModule(_MachineStep(net), [observation_key, "is_init", state], ["choice_logits", ("next", *state)])
    choose = ProbabilisticTensorDictModule(in_keys={"logits": "choice_logits"}, out_keys=[action_key],
                                           distribution_class=ChoiceDistribution,
                                           distribution_kwargs={"actions": net.actions}, return_log_prob=True)
    critic = ValueOperator(_Critic(net, cells), in_keys=[observation_key, "is_init", state])
    return ProbabilisticTensorDictSequential(step, choose), critic, choose.log_prob_key


class _PPORecipe(Recipe):
    """PPO's data (a collector's batch with GAE's advantages, cut into minibatches per epoch) and loss."""

    name, desc = "finetune", "finetune on the task (PPO)"

    def __init__(self, net, env, observation_key, action_key, config: TaskFinetuneConfig, seed: int, window: int,
                 validate):
        self.net, self.config, self.validate = net, config, validate
        self.actor, self.critic, log_prob_key = _actor_critic(net, observation_key, action_key, config.critic_cells)
        self.loss_module = ClipPPOLoss(self.actor, self.critic, clip_epsilon=config.clip, entropy_bonus=False,
                                       loss_critic_type="smooth_l1", normalize_advantage=True)
        self.loss_module.set_keys(action=action_key, sample_log_prob=log_prob_key)
        self.gae = GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=self.critic, deactivate_vmap=True)
        per_batch = max(int(env.batch_size.numel()), 1) * window
        if config.minibatches > per_batch:
            raise ExplainInputError(f"finetune.minibatches ({config.minibatches}) is more than the {per_batch} steps "
                                    "of a batch (envs x window)")
        self.run_env, self.seed, self.validations = policy_env(env, net.policy(observation_key, action_key)), seed, 0
        self.run_env.set_seed(seed)
        self.collector = Collector(self.run_env, self.actor, frames_per_batch=per_batch,
                                   total_frames=per_batch * config.iterations)
        self.batches, self.generator, self.frames = iter(self.collector), torch.Generator().manual_seed(seed), 0
        self.order, self.mean_reward = None, float("nan")

    def collect(self, iteration: int) -> TensorDictBase:
        batch = next(self.batches)
        self.frames += batch.numel()
        batch = batch.exclude("state_value")
        self.mean_reward = float(batch["next", "reward"].mean())  # a step's, as the env pays it
        batch["next", "reward"] = batch["next", "reward"] * self.config.reward_scale
        with torch.no_grad():
            self.gae(batch)
        batch = batch.reshape(-1)
        self.order = [torch.randperm(batch.shape[0], generator=self.generator).tensor_split(self.config.minibatches)
                      for _ in range(self.config.epochs)]
        return batch

    def loss(self, batch, iteration: int, update: int):
        rows = self.order[update // self.config.minibatches][update % self.config.minibatches]
        losses = self.loss_module(batch[rows])
        actor = losses["loss_objective"] * float(iteration >= self.config.critic_warmup)
        return actor + losses["loss_critic"], {"loss_critic": float(losses["loss_critic"].detach())}

    def after_updates(self, batch, iteration: int) -> None:
        self.collector.update_policy_weights_()

    def record(self, batch, iteration, losses, metrics) -> dict:
        return {"frames": self.frames, "loss": losses[-1], "mean_reward": self.mean_reward, **metrics}

    def evaluate(self) -> dict:
        value = self.validate()
        # The validation ran (and reseeded) the same env: the collector starts its envs' episodes
        # again (a gym vector env would otherwise be stepped past the ends the validation left it
        # at), from seeds of their own (else every stretch after a validation would replay the
        # validation seed's draws); 1000 apart, so the envs of a batch never share a seed.
        self.validations += 1
        self.run_env.set_seed(self.seed + 1000 * self.validations)
        self.collector.reset()
        return {"validation_return": value}

    def postfix(self, record: dict, summary: dict) -> dict:
        return {"val": f"{summary.get('validation_return', float('nan')):.1f}"}

    def close(self) -> None:
        shutdown_collector(self.collector)


def finetune_on_task(net: MooreMachineNet, env, observation_key, action_key, config: TaskFinetuneConfig,
                     seed: int = 0, max_steps: int = 1000, progress: bool = True,
                     validation_seed: int | None = None) -> list[dict]:
    """Trains ``net`` in place by PPO on ``env``'s reward (see the module's docstring); returns the
    validation records and which weights were kept. The collector's episodes start from ``seed``,
    the validation episodes from ``validation_seed`` (default ``seed + 30_000``). Deterministic for
    a seed; the global RNG is left as it was. ``config.iterations == 0`` returns ``[]`` and leaves
    ``net`` as it is."""
    if config.iterations == 0:
        return []
    batch = max(int(env.batch_size.numel()), 1)
    episodes = -(-config.validation_episodes // batch) * batch
    policy = net.policy(observation_key, action_key)
    val_seed = seed + 30_000 if validation_seed is None else validation_seed

    def validate() -> float:
        return mean_return(policy, env, episodes, val_seed, max_steps)

    t = time.perf_counter()
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        before = {"iteration": 0, "validation_return": validate()}
        start = {k: v.detach().clone() for k, v in net.state_dict().items()}
        recipe = _PPORecipe(net, env, observation_key, action_key, config, seed, config.window or max_steps, validate)
        optimizer = torch.optim.Adam([{"params": list(net.parameters()), "lr": config.lr},
                                      {"params": list(recipe.critic.parameters()), "lr": config.critic_lr}])
        settings = LoopSettings(config.iterations, config.epochs * config.minibatches, grad_clip=config.max_grad_norm,
                                eval_every=config.validate_every, best=("validation_return", "max"),
                                skip_nonfinite=True)
        result = train(recipe, net, optimizer, settings, progress=progress)
    history = [before] + [{k: r[k] for k in ("iteration", "validation_return", "mean_reward", "frames")}
                          for r in result.history]
    kept = result.best["iteration"] if result.best is not None else 0
    if result.best is None or not result.best["validation_return"] > before["validation_return"]:
        net.load_state_dict(start)  # no finetuned weights returned more than the imitated ones
        kept = 0
    kept_return = result.best["validation_return"] if kept else before["validation_return"]
    history.append({"kept_weights_of_iteration": kept, "validation_return": kept_return,
                    "seconds": time.perf_counter() - t})
    return history
