"""A² on a per-axis Moore machine network: its records, and its machine checked against it.

An :class:`~torchrl_a2.modules.AxisMooreNet` is one machine shared by the three axes, so its
machine is read off *axis-episodes*: each episode's x, y and z axes are three runs of the same
machine. :func:`record_axis_codes` lays them out as the analysis reads a recording
(:func:`~torchrl_a2.analysis.record_codes`' ``[E, T]`` TensorDict, with ``3 E`` rows), and
:func:`axis_machine_fidelity` runs a reduced machine on every axis of held-out episodes, beside the
network on the same episodes.

Examples:
    >>> from torchrl_a2.analysis import MooreMachine, minimize
    >>> from torchrl_a2.modules import AxisMooreNet, AxisMooreNetConfig, BalancedTernaryQuantizer
    >>> from torchrl_a2.envs import PlatformConfig
    >>> oq = BalancedTernaryQuantizer.fit(torch.randn(500, 2), code_width=6, role="observation")
    >>> net = AxisMooreNet(oq, AxisMooreNetConfig(state_units=3, cells=(16,), action_cells=(8,)))
    >>> platform = PlatformConfig(max_steps=20)
    >>> records, rollout = record_axis_codes(net, episodes=4, seed=0, platform=platform)
    >>> records.batch_size, rollout.batch_size
    (torch.Size([12, 20]), torch.Size([4, 20]))
    >>> reduced = minimize(MooreMachine.from_rollouts(records, on_conflict="raise"))
    >>> fid = axis_machine_fidelity(net, reduced, episodes=4, seed=1, platform=platform)
    >>> 0.0 <= fid["action_agreement"] <= 1.0, fid["network_R"] > 0
    (True, True)
"""
from __future__ import annotations

from pathlib import Path
import time

import torch
from tensordict import TensorDict

from torchrl_a2.analysis import RecordsWriter, compact_records, minimize
from torchrl_a2.explain.machine_policy import MachinePolicy, action_agreement, check_code_widths
from torchrl_a2.analysis.reduced import ReducedMooreMachine
from torchrl_a2.core.artifacts import atomic_write_json
from torchrl_a2.core.devices import on_device
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.evaluation import evaluate, evaluation_episodes
from torchrl_a2.keys import ACTION_CODE, CODE_KEYS, HIDDEN_CODE, OBSERVATION_CODE
from torchrl_a2.explain.extraction import (ExtractConfig, build_machine, extract_progress, key_machine_and_diagrams,
                                  machine_summary)
from torchrl_a2.modules import AxisMooreNet, load_axis_machine
from torchrl_a2.training.backprop import closed_loop_norms

__all__ = ["record_axis_codes", "axis_machine_policy", "axis_machine_fidelity", "extract_axis_machine", "code_counts"]

#: How the report names the net a machine was recorded from.
NET_LABEL = "per-axis Moore machine network (AxisMooreNet)"


def _per_axis(x: torch.Tensor) -> torch.Tensor:
    """``[E, T, 3, w] -> [3E, T, w]``, axis-major: every episode's x axis, then y, then z."""
    e, t = x.shape[:2]
    return x.permute(2, 0, 1, 3).reshape(3 * e, t, x.shape[-1])


def record_axis_codes(net: AxisMooreNet, episodes: int, seed: int,
                      platform: PlatformConfig | None = None) -> tuple[TensorDict, TensorDict]:
    """The net's codes in ``episodes`` fixed-seed episodes (:func:`~torchrl_a2.evaluation.evaluate`'s),
    recorded on the CPU (a copy of the net is moved there if it lives elsewhere).

    Returns the axis-episodes ``[3E, T]`` in the analysis's layout (axis-major; ``hidden_code`` with
    the extra unit, the all-zero initial state flagged, the initial action code of the zero action,
    and per-axis ``action``, ``observation`` and ``disturbance``) and the rollout ``[E, T]`` itself.
    """
    platform = platform if platform is not None else PlatformConfig()
    net = on_device(net, torch.device("cpu"))
    with torch.no_grad():
        rollout = evaluate(net.policy, platform, episodes=episodes, seed=seed, return_trajectories=True).rollout
    e, t = rollout.shape
    hidden = _per_axis(rollout[HIDDEN_CODE])
    obs = rollout["observation"]
    zero_action = net.action_code(torch.tensor(float(len(net.action_levels) // 2))).cpu()
    data = TensorDict(
        observation_code=_per_axis(rollout[OBSERVATION_CODE]),
        hidden_code=torch.cat([hidden, hidden.new_zeros(3 * e, t, 1)], -1),
        action_code=_per_axis(rollout[ACTION_CODE]),
        mask=torch.ones(3 * e, t, dtype=torch.bool),
        initial_hidden_code=torch.cat([hidden.new_zeros(3 * e, t, net.state_units), hidden.new_ones(3 * e, t, 1)], -1),
        initial_action_code=zero_action.expand(3 * e, t, -1).clone(),
        action=_per_axis(rollout["action"].unsqueeze(-1)),
        observation=_per_axis(torch.stack([obs[..., :3], obs[..., 3:]], -1)),
        disturbance=_per_axis(rollout["disturbance"].unsqueeze(-1)),
        batch_size=[3 * e, t])
    return data, rollout


def axis_machine_policy(net: AxisMooreNet, reduced: ReducedMooreMachine, **kwargs) -> MachinePolicy:
    """``reduced`` run as a policy of one axis with the net's OQ and action levels: it reads an axis's
    ``[position, velocity]`` and writes its action ``[..., 1]`` (``kwargs`` go to ``MachinePolicy``).
    Refuses a machine recorded with other code widths, naming both."""
    check_code_widths(reduced, net.observation_code_width, net.action_code_width, writer="the net",
                      why="the machine was recorded from another net")

    def encode(obs):
        return net.oq.encode(obs)

    def decode_observation(code):
        return net.oq.decode(torch.as_tensor(code, dtype=torch.float32))

    def decode_action(code):
        return net.decode_action(torch.as_tensor(code, dtype=torch.float32))
    return MachinePolicy(reduced, encode, decode_action, observation_decoder=decode_observation, observation_width=2,
                         **kwargs)


def axis_machine_fidelity(net: AxisMooreNet, reduced: ReducedMooreMachine, episodes: int = 100, seed: int = 30001,
                          platform: PlatformConfig | None = None) -> dict:
    """The reduced machine run on every axis of ``episodes`` held-out episodes, beside the net.

    The machine acts alone (it never asks the network); the network runs alongside on the very
    observations and applied actions of the machine's loop, and a step agrees when both pick the
    same action. The network's own R is measured on the same episodes in its own closed loop.
    Returns the agreement, the fallback fractions, and R and reward of both. Runs on the CPU.
    """
    platform = platform if platform is not None else PlatformConfig()
    net = on_device(net, torch.device("cpu"))
    machine = axis_machine_policy(net, reduced)
    env = evaluation_episodes(episodes, seed=seed, config=platform)
    start = env.reset()["observation"]
    machine_actions, net_actions = [], []

    def machine_step(observation, prev_action, carried):
        e = observation.shape[0]
        machine_state, net_state = (None, None) if carried is None else carried
        axis_obs = torch.stack([observation[:, :3], observation[:, 3:]], -1).reshape(3 * e, 2)
        td = TensorDict(observation=axis_obs, is_init=torch.full((3 * e, 1), machine_state is None),
                        batch_size=[3 * e])
        if machine_state is not None:
            td["machine_state"] = machine_state
        td = machine(td)
        action = td["action"].reshape(e, 3).to(observation.dtype)
        net_action, net_state, _ = net.step(observation, prev_action, net_state)
        machine_actions.append(action)
        net_actions.append(net_action)
        return action, (td["next", "machine_state"], net_state)

    def net_step(observation, prev_action, state):
        action, state, _ = net.step(observation, prev_action, state)
        return action, state

    with torch.no_grad():
        m_norms = closed_loop_norms(machine_step, start, env.disturbance_params, platform)
        n_norms = closed_loop_norms(net_step, start, env.disturbance_params, platform)
    stats = machine.stats()
    lo, hi = 150 * platform.max_steps // 200, platform.max_steps
    m_R, n_R = (n[:, lo:hi + 1].max(1).values.mean().item() for n in (m_norms, n_norms))
    # one machine per axis: a step of the machine is an axis-step
    agreement = action_agreement(torch.stack(machine_actions).unsqueeze(-1), torch.stack(net_actions).unsqueeze(-1),
                                 atol=1e-4)
    return {"episodes": episodes, "seed": seed, "action_agreement": agreement,
            "fallback_fraction": (stats["observation_fallbacks"] + stats["transition_fallbacks"]) / max(stats["steps"], 1),
            "observation_fallback_fraction": stats["observation_fallback_fraction"],
            "transition_fallback_fraction": stats["transition_fallback_fraction"],
            "R": m_R, "network_R": n_R, "ratio": m_R / n_R,
            "reward": -m_norms[:, 1:].sum(1).mean().item(), "network_reward": -n_norms[:, 1:].sum(1).mean().item()}


def _distinct(x: torch.Tensor) -> int:
    return len(torch.unique(x.reshape(-1, x.shape[-1]), dim=0))


def code_counts(data: TensorDict, rollout: TensorDict) -> dict:
    """Distinct codes of each kind, per axis (``data``: the axis-episodes of :func:`record_axis_codes`,
    without the initial-state unit) and jointly (``rollout``: the three axes' tuple at each step)."""
    return {key_: {"per_axis": _distinct(data[key_][..., :-1] if key_ == HIDDEN_CODE else data[key_]),
                   "joint": _distinct(rollout[key_].flatten(-2))} for key_ in CODE_KEYS}


def _complete_machine(net: AxisMooreNet, mmn, cfg, platform_cfg: PlatformConfig, timing: dict, step) -> dict:
    """The machine completed by asking the net every (reachable state, recorded code) pair, minimized
    exactly, and run alone on the held-out episodes beside the net (the same as the recorded one's)."""
    from torchrl_a2.explain.complete import complete_machine, minimize_complete
    from torchrl_a2.explain.source import AxisMachineSource

    step("the machine completed by asking the net, and checked again")
    t = time.perf_counter()
    completed, info = complete_machine(mmn, AxisMachineSource(net))
    reduced = minimize_complete(completed) if info["complete"] else minimize(completed)
    timing["complete_machine_s"] = time.perf_counter() - t
    stats = axis_machine_fidelity(net, reduced, cfg.policy_episodes, cfg.seed + 1, platform_cfg)
    return {**info, "reduced_states": int(reduced.n_states), "state_lower_bound": int(reduced.lower_bound),
            "proven_minimal": bool(reduced.proven_minimal), "observation_groups": int(reduced.n_observations),
            "machine_policy": stats}


def extract_axis_machine(checkpoint, out_dir, config: dict, platform: dict | None = None, progress: bool = True,
                         device=None) -> dict:
    """:func:`~torchrl_a2.explain.extraction.extract_machine` for an :class:`~torchrl_a2.modules.AxisMooreNet`
    checkpoint: the machine of its axis-episodes (``extract.episodes`` episodes, three axis-episodes
    each), minimized, keyed on the x axes of ``extract.key_episodes`` episodes, their cycles, diagrams,
    and the reduced machine run on every axis of ``extract.policy_episodes`` held-out episodes.

    Writes the files ``extract_machine`` writes (``records/`` holds the axis-episodes);
    ``summary.json`` counts codes per axis and jointly (the three axes' tuple at each step). Runs on
    the CPU whatever ``device`` (a small net; the records are built in memory, not streamed).
    Refuses a platform whose saturation is not the net's: the clipped previous action would then
    not be the state's own, and the recorded machine not a function of its codes.
    """
    cfg = ExtractConfig.from_dict(config)
    out = Path(out_dir)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    platform_cfg = PlatformConfig.from_dict(platform or {})
    net, _ = load_axis_machine(checkpoint)
    net.eval()
    bound = platform_cfg.bound_tensor()
    if not bool(torch.allclose(bound, torch.full_like(bound, net.config.bound))):
        raise ValueError(f"{checkpoint}: the net's actions span +-{net.config.bound} but the platform's action_bound "
                         f"is {bound.tolist()}; extract it on a platform of its own saturation")
    timing = {}
    bar, step = extract_progress(progress, cfg.episodes, 6 + cfg.complete_machine)
    t = time.perf_counter()
    data, rollout = record_axis_codes(net, cfg.episodes, cfg.seed, platform_cfg)  # on the CPU: a small net
    writer = RecordsWriter(out / "records", int(data.shape[0]))  # int8 codes, memory-mapped, as extract_machine's
    writer.write(compact_records(data))
    writer.close()
    timing["record_s"] = time.perf_counter() - t
    mmn, reduced, report, json_written = build_machine(data, out, cfg, timing, step)
    # The key machine studies the x axes (axis-episode e is episode e's x axis); the figure draws all three.
    key, cycles, rendered = key_machine_and_diagrams(
        reduced, out, cfg, "KMMN of the per-axis Moore machine network (x axis)", rollout, step)

    step(f"the machine as a policy on {cfg.policy_episodes} held-out episodes")
    t = time.perf_counter()
    policy_stats = axis_machine_fidelity(net, reduced, cfg.policy_episodes, cfg.seed + 1, platform_cfg)
    policy_stats["fallback"] = "recorded"
    timing["machine_policy_s"] = time.perf_counter() - t
    complete = _complete_machine(net, mmn, cfg, platform_cfg, timing, step) if cfg.complete_machine else None
    codes = code_counts(data, rollout)
    summary = {
        "net": NET_LABEL, "per_axis": True,
        "episodes": cfg.episodes, "axis_episodes": int(data.shape[0]), "steps": int(data.shape[1]),
        **machine_summary(mmn, reduced, report, key, cycles, cfg, timing["minimize_s"], json_written,
                          action_code_space=len(net.action_levels),
                          studied_actions=rollout["action"][:cfg.key_episodes],
                          bound=float(platform_cfg.bound_tensor().min())),
        "distinct_codes": {k: v["per_axis"] for k, v in codes.items()},
        "distinct_codes_joint": {k: v["joint"] for k, v in codes.items()},
        "machine_policy": policy_stats,
        **({"complete_machine": complete} if complete is not None else {}),
        "timing": timing,
        "rendered": rendered,
        "device": "cpu",
    }
    atomic_write_json(out / "summary.json", summary)
    step("done")
    bar.close()
    return summary["sizes"]
