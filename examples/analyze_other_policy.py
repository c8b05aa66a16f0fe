"""A² on a policy that is not the DOB-net: a GRU policy trained briefly on gymnasium's CartPole-v1.

One file, top to bottom, nothing of the package's own training or env code: only its quantizers
(QBN, ``insert_quantizers``) and its analysis (Moore machine, minimization, key machine, cycles).

1. CartPole-v1 through ``torchrl.envs.GymEnv`` (batched with ``SerialEnv``), ``InitTracker`` and
   the GRU's primer.
2. A GRU policy (``GRUModule`` + MLP head + ``ProbabilisticActor(OneHotCategorical)``) and an MLP
   critic, trained briefly with TorchRL's ``Collector`` + ``ClipPPOLoss`` + ``GAE``.
3. Rollouts of the deterministic policy; an observation QBN (OQ) trained on them and inserted, then
   a hidden-state QBN (HQ) trained on the hidden states of that policy and inserted in the
   recurrence. The action is discrete: its code is the one-hot action itself, no AQ.
4. Codes of the quantized policy over N episodes (``record_codes``: an ``[E, T]`` TensorDict with a
   ``mask``), the Moore machine, its minimization and verification, the key machine, cycles and a DOT file,
   and the reduced machine run closed-loop in CartPole in place of the network.

    python examples/analyze_other_policy.py              # about a minute of one CPU core
    python examples/analyze_other_policy.py --full       # the longer run (twice the PPO frames): about 2 minutes
    python examples/analyze_other_policy.py --frames 1024 --max-steps 60 --qbn-steps 50 --episodes 8   # smoke run

The GRU needs no memory on CartPole (the observation is the full state), so the machine mostly
encodes "which observation region am I in"; the point is the plumbing, not the task.
"""
import argparse
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, GymEnv, InitTracker, RewardSum, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, GRUModule, OneHotCategorical, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_a2.analysis import MooreMachine, minimize, record_codes
from torchrl_a2.modules.graph import insert_quantizers
from torchrl_a2.modules import hidden_quantizer, observation_quantizer
from torchrl_a2.training.qbn import train_quantizer

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--env", default="CartPole-v1", help="a gymnasium id with a discrete action space")
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--full", action="store_true", help="the longer run: 40k PPO frames, 3000 QBN steps, 20 s "
                    "for minimize() (the defaults: 20k, 1500, 5 s)")
parser.add_argument("--frames", type=int, default=None, help="PPO training frames (default 20k; --full 40k)")
parser.add_argument("--num-envs", type=int, default=8, help="envs stepped together (SerialEnv)")
parser.add_argument("--rollout-len", type=int, default=64, help="steps per env per PPO batch")
parser.add_argument("--epochs", type=int, default=4, help="PPO epochs per batch")
parser.add_argument("--lr", type=float, default=2e-3)
parser.add_argument("--hidden", type=int, default=32, help="GRU hidden size")
parser.add_argument("--max-steps", type=int, default=500, help="episode cap for evaluation and recording")
parser.add_argument("--eval-episodes", type=int, default=16)
parser.add_argument("--qbn-episodes", type=int, default=16, help="episodes recorded to train OQ and HQ")
parser.add_argument("--obs-code", type=int, default=16, help="OQ code width")
parser.add_argument("--hidden-code", type=int, default=32, help="HQ code width")
parser.add_argument("--qbn-steps", type=int, default=None, help="gradient steps per quantizer (default 1500; --full 3000)")
parser.add_argument("--episodes", type=int, default=32, help="episodes recorded for the Moore machine")
parser.add_argument("--time-limit", type=float, default=None, help="seconds for minimize() (default 5; --full 20)")
parser.add_argument("--out", default="runs/analyze_other_policy", help="where the DOT/SVG diagrams go")
parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for these small nets)")
args = parser.parse_args()
for name, quick, full in (("frames", 20_000, 40_000), ("qbn_steps", 1500, 3000), ("time_limit", 5.0, 20.0)):
    if getattr(args, name) is None:
        setattr(args, name, full if args.full else quick)

torch.set_num_threads(args.threads)  # 1 thread is ~10x faster than 2 for these small nets
torch.manual_seed(args.seed)
start = time.perf_counter()

# --- 1. the task: CartPole through gymnasium, batched, with is_init and the GRU's state ---------------
probe = GymEnv(args.env)
obs_dim, n_actions = probe.observation_spec["observation"].shape[-1], probe.action_spec.shape[-1]
probe.close()

gru = GRUModule(obs_dim, args.hidden, in_keys=["observation", "recurrent_state", "is_init"],
                out_keys=["features", ("next", "recurrent_state")],
                recurrent_backend="pad")  # "scan" compiles per shape: much slower for a short CPU run


def close(env):
    env.close()
    # A closed SerialEnv/ParallelEnv raises torch's thread count (meant for ParallelEnv workers): set it back.
    torch.set_num_threads(args.threads)


def make_env(n, seed, primer=None):
    # No ObservationNorm here: with break_when_all_done (run_episodes) torchrl 0.14 re-applies it to the
    # observation of envs that have stopped stepping, so what the policy reads there blows up.
    env = TransformedEnv(SerialEnv(n, lambda: GymEnv(args.env)), Compose(
        InitTracker(), RewardSum(), primer if primer is not None else gru.make_tensordict_primer()))
    env.set_seed(seed)
    return env


# --- 2. a GRU actor, an MLP critic (CartPole's observation is the full state) -------------------------
head = TensorDictModule(MLP(args.hidden, n_actions, num_cells=[64], activation_class=nn.Tanh), ["features"], ["logits"])
actor = ProbabilisticActor(TensorDictSequential(gru, head), in_keys=["logits"], out_keys=["action"],
                           distribution_class=OneHotCategorical, return_log_prob=True)
critic = ValueOperator(MLP(obs_dim, 1, num_cells=[64, 64], activation_class=nn.Tanh), in_keys=["observation"])


def run_episodes(policy, n, seed, primer=None):
    """One episode per env, deterministic policy (None: random actions): (rollout [n, T], mask [n, T], returns [n])."""
    env = make_env(n, seed, primer)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        # Done envs stop stepping (their last step is repeated) until every env has finished once.
        td = env.rollout(args.max_steps, policy, break_when_any_done=False, break_when_all_done=True)
    close(env)
    done = td["next", "done"].squeeze(-1).long()
    mask = (done.cumsum(1) - done) == 0  # every step up to and including the first done
    returns = (td["next", "reward"].squeeze(-1) * mask).sum(1)
    return td, mask, returns


def show(name, returns):
    print(f"[{time.perf_counter() - start:4.0f}s] {name:<34} mean return {returns.mean():7.1f}  "
          f"(min {returns.min():.0f}, max {returns.max():.0f}, {len(returns)} episodes)", flush=True)


show("random actions", run_episodes(None, args.eval_episodes, args.seed + 1)[2])
show("GRU policy, untrained", run_episodes(actor, args.eval_episodes, args.seed + 1)[2])

loss_module = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01, critic_coeff=0.5,
                          loss_critic_type="l2", normalize_advantage=True)
advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic)  # MLP critic: no recurrent mode needed
optim = torch.optim.Adam(loss_module.parameters(), lr=args.lr)
frames_per_batch = args.num_envs * args.rollout_len
n_batches = max(1, round(args.frames / frames_per_batch))
collector = Collector(make_env(args.num_envs, args.seed), actor, frames_per_batch=frames_per_batch,
                      total_frames=n_batches * frames_per_batch)
for i, batch in enumerate(collector):  # batch: [num_envs, rollout_len], time last as recurrent mode wants
    with torch.no_grad():
        advantage(batch)
    for _ in range(args.epochs):
        # Minibatches of whole env rows keep the sequences intact for the GRU's recurrent mode.
        for rows in torch.randperm(args.num_envs).chunk(2):
            losses = loss_module(batch[rows])
            loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
            optim.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(loss_module.parameters(), 0.5)
            optim.step()
    for group in optim.param_groups:  # linear learning-rate decay
        group["lr"] = args.lr * max(0.0, 1 - (i + 1) / n_batches)
    finished = batch["next", "episode_reward"][batch["next", "done"]]
    if i % 10 == 0 or i == n_batches - 1:
        print(f"  batch {i:3d}  frames {(i + 1) * batch.numel():6d}  train episode return "
              f"{finished.mean().item() if finished.numel() else float('nan'):6.1f}", flush=True)
collector.shutdown()  # closes its env
torch.set_num_threads(args.threads)
_, _, trained = run_episodes(actor, args.eval_episodes, args.seed + 1)
show("GRU policy, trained (deterministic)", trained)

# --- 3. quantizers: OQ on the observations, then HQ on the hidden states, inside the recurrence -------
def train_standardized(qbn, x, loss="mse"):
    """``train_quantizer`` on standardized ``x``, the scaling then folded into the QBN (raw in, raw out).

    Plain MSE on raw values ignores the small-variance components (the pole angle, some GRU units),
    and those are the ones the policy is sensitive to: trained on raw values, OQ and HQ each cut
    the return several-fold here.
    """
    return train_quantizer(qbn, x, qbn.role, steps=args.qbn_steps, lr=3e-3, loss=loss, standardize=True,
                           progress=False)


td, mask, _ = run_episodes(actor, args.qbn_episodes, args.seed + 2)
oq = observation_quantizer(obs_dim, args.obs_code, encoder_cells=(64, 32), decoder_cells=(32,), seed=args.seed)
mse = train_standardized(oq, td["observation"][mask])
print(f"OQ: {obs_dim} -> {args.obs_code} ternary units, reconstruction MSE {mse:.4f}")
with_oq = insert_quantizers(actor, observation=oq)
show("GRU policy + OQ", run_episodes(with_oq, args.eval_episodes, args.seed + 1)[2])

td, mask, _ = run_episodes(with_oq, args.qbn_episodes, args.seed + 3)
h = td["next", "recurrent_state"][mask].flatten(1)  # the states HQ will sit on: [N, num_layers * hidden]
hq = hidden_quantizer(args.hidden, args.hidden_code, encoder_cells=(64, 48), decoder_cells=(48, 64),
                      output_bound=None, seed=args.seed)
mse = train_standardized(hq, h, loss="recursive")
print(f"HQ: {args.hidden} -> {args.hidden_code} ternary units, reconstruction MSE {mse:.4f}")
quantized = insert_quantizers(actor, observation=oq, hidden=hq)
show("GRU policy + OQ + HQ (quantized)", run_episodes(quantized, args.eval_episodes, args.seed + 1)[2])

# --- 4. the Moore machine of the quantized policy ---------------------------------------------------
# record_codes rolls the quantized policy out (one episode per env, until all have ended) and returns the
# [E, T] TensorDict the analysis reads: codes, the valid-step mask, and the initial state (the all-zero GRU
# state, which is no decoded hidden code: a state of its own). The one-hot action is its own code (no AQ).
env = make_env(args.episodes, args.seed + 4)
records = record_codes(quantized, env, max_steps=args.max_steps, action_code_key="action")
close(env)
print(f"recorded {records.shape[0]} episodes, {int(records['mask'].sum())} steps")

machine = MooreMachine.from_rollouts(records)
print(f"raw machine:     {machine.n_states} states, {machine.n_observations} observations, {machine.n_actions} actions")
reduced = minimize(machine, time_limit=args.time_limit)
bound = "proven minimal" if reduced.proven_minimal else f"lower bound {reduced.lower_bound}"
print(f"reduced machine: {reduced.n_states} states ({bound}), {reduced.n_observations} observation groups, "
      f"{reduced.n_actions} actions")
report = reduced.verify(records)
print(f"verification: {report}")

out = Path(args.out)
try:
    from torchrl_a2.analysis.diagrams import kmmn_to_dot, render, write_dot
    from torchrl_a2.analysis.keymachine import KeyMooreMachine
    from torchrl_a2.explain.machine_policy import MachinePolicy
    from torchrl_a2.analysis.switching import analyse_cycles
except ImportError as err:  # optional parts of the analysis not in this version of the package
    print(f"note: key machine / cycles / diagrams / machine policy not available ({err}): "
          "stopping at the reduced machine")
else:
    kmmn = KeyMooreMachine.from_machine(reduced, threshold=0.85, structural=True)
    print(kmmn.summary())
    print(kmmn.key_state_table(markdown=False))
    print("cycles:", analyse_cycles(kmmn).summary())
    out.mkdir(parents=True, exist_ok=True)
    dot = kmmn_to_dot(kmmn, title=f"{args.env}: key Moore machine of a quantized GRU policy")
    print(f"diagram: {write_dot(dot, out / 'kmmn.dot')}")
    try:
        print(f"diagram: {render(dot, out / 'kmmn.svg')}")
    except RuntimeError as err:  # no Graphviz
        print(f"note: {err}")

    # The reduced machine in place of the network: OQ's encoder in, the one-hot action out.
    # Observation codes never recorded fall back to the nearest recorded one (MachinePolicy's docs).
    machine_policy = MachinePolicy(reduced, oq.encode,
                                   lambda code: nn.functional.one_hot(code.argmax(-1), n_actions))
    td, mask, machine_returns = run_episodes(machine_policy, args.eval_episodes, args.seed + 1,
                                             primer=machine_policy.make_tensordict_primer())
    show("reduced machine, closed loop", machine_returns)
    with torch.no_grad():
        codes = oq.encode(td["observation"][mask]).to(torch.int8).numpy()
    unknown = (reduced.observation_index.lookup(codes) < 0).mean()
    print(f"  {unknown:.0%} of its steps read an observation code the recording never saw")

print(f"total time {time.perf_counter() - start:.0f} s wall, {time.process_time():.0f} s CPU")
