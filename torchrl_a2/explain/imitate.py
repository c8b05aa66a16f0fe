"""Training a Moore machine network to imitate any TorchRL policy: DAgger on the policy's own rollouts.

Each round rolls the env out with a mixture (the policy acts with probability ``beta ** round`` at
each step, the machine network otherwise), labels every visited step with the policy's
deterministic action, adds the episodes to the data of the last ``keep_rounds`` rounds, and trains
the network on whole episodes, unrolled from its initial state, with the cross-entropy of its
action choices (straight through its rounding). Round 0 is the policy alone. Over the first
``anneal_rounds`` rounds the state's rounding is blended in and the episodes' horizon grows (a
curriculum: a memory is learned on short prefixes first). The weights kept are
those that agreed best with the policy on a round's fresh episodes (collected before that round's
training), as straight-through training can undo a round's gains; or, with ``keep="return"``, those
whose episodes returned most among the rounds where the policy acted on at most 1% of the steps
(the network in its own closed loop).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl.envs import Compose
from torchrl.modules.utils import get_primers_from_module

from torchrl_a2.modules.moore_net import MooreMachineNet
from torchrl_a2.training.loop import LoopSettings, Recipe, train

from .envs import ExplainInputError, policy_env, rollout_episodes
from .fidelity import episode_returns

__all__ = ["ImitationConfig", "imitate_policy"]

KEEP = ("agreement", "return")


def _own_loop(beta: float, r: int) -> bool:
    """Whether round ``r``'s episodes are the network's own closed loop (the policy acts on at most 1%)."""
    return beta ** r <= 0.01 + 1e-12


@dataclass(frozen=True)
class ImitationConfig:
    """DAgger's settings (see the module's docstring).

    Args:
        rounds: DAgger rounds (round 0: the policy alone).
        episodes_per_round: episodes collected a round (a multiple of the env's batch size).
        updates_per_round: optimizer steps a round, each on ``batch_episodes`` whole episodes.
        batch_episodes: episodes a step.
        lr, lr_min: Adam's learning rate, decayed (cosine) from ``lr`` to ``lr_min`` over the rounds.
        beta: the policy acts with probability ``beta ** round``.
        anneal_rounds: over the first rounds the state's rounding is blended in, from none (a plain
            recurrent net, which learns a memory readily) to full at this round and after; only
            fully rounded weights are kept.
        memory_weight: while the rounding is blended in, the net's state must also let a linear head
            read the policy's own recurrent state (its primers' keys, standardized), with this weight:
            a dense signal of what to remember (0: actions only).
        keep_rounds: rounds of data kept (DAgger's aggregate, bounded).
        keep: which round's weights are kept: ``"agreement"`` (the round whose fresh episodes agreed
            most with the policy) or ``"return"`` (the round whose episodes returned most, among
            those where ``beta ** round <= 0.01``: at about 90% agreement, masked Pendulum's
            machine returned anywhere from -242 to -593 between configs).
        max_steps: the step cap of an episode.
        seed: seeds the initial weights' draw, the mixture and the env (round ``r`` uses ``seed + r``).
    """

    # 20: with 10, a random 6-state machine of 3 outputs was imitated on 99.6% of the steps and its
    # machine had 14 states; with 20 it was exact (benchmarks/explain_automata.py)
    rounds: int = 20
    episodes_per_round: int = 64
    updates_per_round: int = 100
    batch_episodes: int = 32
    lr: float = 3e-3
    lr_min: float = 3e-4
    beta: float = 0.5
    anneal_rounds: int = 4
    memory_weight: float = 0.0
    keep_rounds: int = 5
    keep: str = "agreement"
    max_steps: int = 1000
    seed: int = 0

    def __post_init__(self):
        for name in ("rounds", "episodes_per_round", "updates_per_round", "batch_episodes", "keep_rounds", "max_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ExplainInputError(f"imitation.{name} must be a positive int, got {v!r}")
        if not (0 < self.lr_min <= self.lr):
            raise ExplainInputError(f"imitation.lr and lr_min must satisfy 0 < lr_min <= lr, got {self.lr} and {self.lr_min}")
        if isinstance(self.anneal_rounds, bool) or not isinstance(self.anneal_rounds, int) \
                or not 0 <= self.anneal_rounds < self.rounds:
            raise ExplainInputError(f"imitation.anneal_rounds must be an int in [0, rounds), got {self.anneal_rounds!r}")
        if not self.memory_weight >= 0:
            raise ExplainInputError(f"imitation.memory_weight must be >= 0, got {self.memory_weight!r}")
        if not 0 <= self.beta <= 1:
            raise ExplainInputError(f"imitation.beta must be in [0, 1], got {self.beta!r}")
        if self.keep not in KEEP:
            raise ExplainInputError(f"imitation.keep must be one of {KEEP}, got {self.keep!r}")
        if self.keep == "return" and not any(_own_loop(self.beta, r) for r in range(max(1, self.anneal_rounds), self.rounds)):
            raise ExplainInputError(f"imitation.keep='return' needs a round r >= max(1, anneal_rounds) where the policy "
                                    f"acts on at most 1% of the steps (beta ** r <= 0.01): none of {self.rounds} rounds "
                                    f"with beta {self.beta} has one")

    def to_dict(self) -> dict:
        return asdict(self)


class _Mixture(TensorDictModuleBase):
    """Runs the policy (its action kept as ``teacher_action``) and the machine network on every step,
    then acts with the policy's action where a draw under ``p_teacher`` says so."""

    def __init__(self, teacher, student, action_key, p_teacher: float, generator: torch.Generator):
        super().__init__()
        self.teacher, self.student, self.action_key = teacher, student, action_key
        self.p_teacher, self.generator = p_teacher, generator
        self.in_keys = list(dict.fromkeys([*teacher.in_keys, *student.in_keys]))
        self.out_keys = list(dict.fromkeys([*teacher.out_keys, *student.out_keys, "teacher_action"]))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.teacher(td)
        teacher_action = td.get(self.action_key).clone()
        td.set("teacher_action", teacher_action)
        td = self.student(td)
        if self.p_teacher > 0:
            batch = teacher_action.shape[:len(td.batch_size)]
            pick = torch.rand(batch, generator=self.generator) < self.p_teacher
            pick = pick.reshape(batch + (1,) * (teacher_action.dim() - len(batch)))
            td.set(self.action_key, torch.where(pick, teacher_action, td.get(self.action_key)))
        return td


def _memory_keys(policy) -> list:
    """The keys of the policy's recurrent state (its primers'), as written under ``"next"``."""
    primers = get_primers_from_module(policy, warn=False)
    parts = [] if primers is None else list(primers) if isinstance(primers, Compose) else [primers]
    return [("next", *((k,) if isinstance(k, str) else k)) for p in parts for k in p.primers.keys(True, True)]


def _round_data(td: TensorDict, net: MooreMachineNet, observation_key: str, memory_keys: list) -> TensorDict:
    labels = net.actions.index_of(td["teacher_action"].to(torch.float32) if net.actions.kind != "categorical"
                                  else td["teacher_action"])
    out = TensorDict(observation=td[observation_key].to(torch.float32), label=labels.reshape(*td.shape, -1),
                     valid=td["valid"], batch_size=td.shape)
    if memory_keys:  # the policy's own memory after each step, flattened
        out["memory"] = torch.cat([td[k].reshape(*td.shape, -1).to(torch.float32) for k in memory_keys], -1)
    return out


def _sequence_loss(net: MooreMachineNet, batch: TensorDict, horizon: int, memory_head=None,
                   memory_scale=None) -> torch.Tensor:
    """Cross-entropy of the net's choices against the labels, unrolled over the first ``horizon``
    steps of each episode; plus, with ``memory_head``, the squared error of reading the policy's own
    (standardized) memory off the net's state."""
    state, losses = None, []
    obs, label, valid = batch["observation"], batch["label"], batch["valid"][:, :horizon].float()
    for t in range(min(horizon, obs.shape[1])):
        _, state, _ = net.step(obs[:, t], state)
        logits = net.logits(state)  # [B, entries, choices]
        ce = torch.nn.functional.cross_entropy(logits.flatten(0, 1), label[:, t].flatten(), reduction="none")
        loss = ce.reshape(obs.shape[0], -1).mean(-1)
        if memory_head is not None:
            target = (batch["memory"][:, t] - memory_scale[0]) / memory_scale[1]
            loss = loss + ((memory_head(state) - target) ** 2).mean(-1)
        losses.append(loss * valid[:, t])
    return torch.stack(losses, 1).sum() / valid.sum().clamp_min(1.0)


def _check_teacher(td: TensorDict, action_key) -> None:
    action = td["teacher_action"]
    if action.is_floating_point() and not bool(torch.isfinite(action[td["valid"]]).all()):
        raise ExplainInputError(f"the policy wrote NaN or infinite values under {action_key!r}")


class _DAggerRecipe(Recipe):
    """DAgger's rounds for :func:`imitate_policy`: a round's data is the mixture's fresh episodes added
    to the pool of the last ``keep_rounds`` rounds (with the round's horizon), its loss a sampled
    batch's sequence loss; the weights that agreed best before a round's training are kept aside."""

    name, desc = "imitate", "imitate (DAgger)"

    def __init__(self, net: MooreMachineNet, policy, env, observation_key: str, action_key: str,
                 config: ImitationConfig):
        self.net, self.policy, self.config = net, policy, config
        self.observation_key, self.action_key = observation_key, action_key
        self.student = net.policy(observation_key, action_key)
        self.memory_keys = _memory_keys(policy) if config.memory_weight > 0 else []
        self.run_env = policy_env(env, policy, self.student)
        self.generator = torch.Generator().manual_seed(config.seed)
        with torch.random.fork_rng():
            torch.manual_seed(config.seed)
            width = sum(policy_env(env, policy).observation_spec[k[1:]].shape[len(env.batch_size):].numel()
                        for k in self.memory_keys)
            self.memory_head = torch.nn.Linear(net.state_units, width) if self.memory_keys else None
        self.params = [*net.parameters(), *(self.memory_head.parameters() if self.memory_head is not None else [])]
        self.memory_scale, self.kept, self.history = None, [], []
        # the weights that scored best (agreement or return, config.keep) on a round's fresh episodes
        self.best = (-float("inf"), None, None, None)

    def collect(self, r: int) -> tuple:
        net, config = self.net, self.config
        net.rounding = min(1.0, r / config.anneal_rounds) if config.anneal_rounds else 1.0
        mixture = _Mixture(self.policy, self.student, self.action_key, config.beta ** r, self.generator)
        td = rollout_episodes(self.run_env, mixture, config.episodes_per_round, config.seed + r, config.max_steps)
        _check_teacher(td, self.action_key)
        data = _round_data(td, net, self.observation_key, self.memory_keys)
        if self.memory_head is not None and self.memory_scale is None:  # standardized on the policy's own rollouts
            m = data["memory"][data["valid"]]
            self.memory_scale = (m.mean(0), m.std(0).clamp_min(1e-3) / config.memory_weight ** 0.5)
        agree = float((data["label"] == td["action_choice"].reshape(data["label"].shape)).all(-1)[data["valid"]]
                      .float().mean())
        returns = float(episode_returns(td).double().mean())
        score = agree if config.keep == "agreement" else returns if _own_loop(config.beta, r) else None
        finite = all(bool(torch.isfinite(p).all()) for p in net.parameters())
        if finite and net.rounding == 1.0 and r > 0 and score is not None and score >= self.best[0]:
            self.best = (score, {k: v.clone() for k, v in net.state_dict().items()}, r, agree)
        self.kept = (self.kept + [data])[-config.keep_rounds:]
        pool = _stack(self.kept)
        # A curriculum on the horizon while the rounding is blended in: a memory is learned on short
        # prefixes first (parity over 20 steps was learned from scratch in 1 of 6 seeds without it).
        longest = int(pool["valid"].sum(1).max())
        horizon = longest if net.rounding == 1.0 else max(2, round(longest * (r + 1) / (config.anneal_rounds + 1)))
        return pool, horizon, agree, int(data["valid"].sum()), returns

    def loss(self, data: tuple, r: int, update: int) -> torch.Tensor:
        pool, horizon = data[0], data[1]
        idx = torch.randint(pool.shape[0], (min(self.config.batch_episodes, pool.shape[0]),), generator=self.generator)
        return _sequence_loss(self.net, pool[idx], horizon, self.memory_head if self.net.rounding < 1.0 else None,
                              self.memory_scale)

    def record(self, data: tuple, r: int, losses: list[float], metrics: dict) -> dict:
        self.history.append({"round": r, "loss": losses[-1], "agreement_before": data[2], "steps": data[3],
                             "return_before": data[4]})
        return dict(self.history[-1])

    def postfix(self, record: dict, summary: dict) -> dict:
        return {"loss": f"{record['loss']:.3f}", "agree": f"{record['agreement_before']:.3f}"}


def imitate_policy(net: MooreMachineNet, policy, env, observation_key: str, action_key: str,
                   config: ImitationConfig | None = None, progress: bool = True) -> list[dict]:
    """Trains ``net`` in place to imitate ``policy`` in ``env`` (see the module's docstring).

    Returns a record per round (its loss, the share of steps where the net already picked the
    policy's choice, the steps collected). Uses a generator of its own: the global RNG is left as it was.
    """
    config = config if config is not None else ImitationConfig()
    recipe = _DAggerRecipe(net, policy, env, observation_key, action_key, config)
    optimizer = torch.optim.Adam(recipe.params, lr=config.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=config.rounds * config.updates_per_round,
                                                          eta_min=config.lr_min)
    # An exploding unroll's infinite gradient clips to NaN, and Adam would then make every weight NaN:
    # such a step is skipped.
    settings = LoopSettings(config.rounds, config.updates_per_round, grad_clip=1.0, counter=None,
                            skip_nonfinite=True, unit="round")
    train(recipe, net, optimizer, settings, schedule=schedule, progress=progress)
    net.rounding = 1.0
    history, best = recipe.history, recipe.best
    if best[1] is not None:  # training can undo a round's gains (straight-through rounding): keep the best
        net.load_state_dict(best[1])
        history.append({"kept_weights_of_round": best[2] - 1, "agreement": best[3],
                        **({"return": best[0]} if config.keep == "return" else {})})
    return history


def _stack(datasets: list[TensorDict]) -> TensorDict:
    steps = max(d.shape[1] for d in datasets)
    padded = []
    for d in datasets:
        if d.shape[1] < steps:
            tail = d[:, -1:].expand(d.shape[0], steps - d.shape[1]).clone()
            tail["valid"] = torch.zeros_like(tail["valid"])
            d = torch.cat([d, tail], 1)
        padded.append(d)
    return torch.cat(padded, 0)
