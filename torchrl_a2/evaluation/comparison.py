"""The run's evaluation stage: the references and both DOB-nets on the same fixed-seed episodes."""
from __future__ import annotations

from pathlib import Path

from tqdm.auto import tqdm

from torchrl_a2.core.artifacts import SCHEMA_VERSION, atomic_write_json, save_torch
from torchrl_a2.controllers import make_reference
from torchrl_a2.core.devices import resolve_device
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.evaluation import evaluate, state_trajectory
from torchrl_a2.modules import load_dobnet
from torchrl_a2.modules.quantized import load_quantized
from torchrl_a2.controllers.teacher import TeacherPolicy

__all__ = ["compare_policies", "POLICY_LABELS", "REFERENCE_POLICIES", "DEFAULT_REFERENCES", "resolve_references"]

POLICY_LABELS = {
    "pd": "saturated PD", "dob-pd": "DOB + PD", "dob-pd-lead": "DOB + PD with lead (tuned)",
    "teacher": "teacher (knows the future disturbance)",
    "dobnet": "DOB-net (continuous)", "quantized_oq_aq": "quantized DOB-net with HQ removed (OQ + AQ)",
    "quantized": "quantized DOB-net (OQ + AQ + HQ)",
    "axis_machine": "per-axis Moore machine network",
    "hybrid_machine": "per-axis hybrid Moore machine network",
}
#: The key and label of each kind of explained net an evaluation runs beside the DOB-nets.
EXPLAINED_KINDS = {"axis_moore_net": "axis_machine", "hybrid_moore_net": "hybrid_machine"}


#: The references an evaluation may run beside the nets, and those it runs by default. The teacher
#: (privileged, receding-horizon QP) costs about 45 s per 1000 episodes, most of an evaluation:
#: add it with ``"evaluate": {"references": [..., "teacher"]}``.
REFERENCE_POLICIES = ("pd", "dob-pd", "dob-pd-lead", "teacher")
DEFAULT_REFERENCES = ("pd", "dob-pd", "dob-pd-lead")


def resolve_references(section: dict) -> tuple[str, ...]:
    """``evaluate.references`` checked (default :data:`DEFAULT_REFERENCES`)."""
    refs = section.get("references", list(DEFAULT_REFERENCES))
    if not isinstance(refs, (list, tuple)) or any(r not in REFERENCE_POLICIES for r in refs) or len(set(refs)) != len(refs):
        raise ValueError(f"evaluate.references must list distinct names among {list(REFERENCE_POLICIES)}, got {refs!r}")
    return tuple(refs)


def compare_policies(out_dir, dobnet_path, quantized_path, config: dict, platform: dict, progress: bool = True,
                 example_episodes: int = 8, device=None, axis_machine_path=None) -> dict:
    """Evaluates the references, the DOB-net and the quantized DOB-net on the same episodes, on
    ``device`` (``cpu``, ``auto``, ``cuda[:N]``), and the per-axis (hybrid) Moore machine network of
    ``axis_machine_path`` where one is given (named by its checkpoint kind, :data:`EXPLAINED_KINDS`).

    Writes ``metrics.json`` (summaries), ``episodes.pt`` (per-episode reward and R of each policy,
    and ``example_episodes`` full trajectories of the continuous and quantized nets).
    """
    out_dir = Path(out_dir)
    platform_cfg = PlatformConfig.from_dict(platform or {})
    episodes, seed = int(config.get("episodes", 1000)), int(config.get("seed", 0))
    device = resolve_device(device)
    net, _ = load_dobnet(dobnet_path, device=device)
    qnet, _ = load_quantized(quantized_path, device=device)
    references = {name: (lambda env: TeacherPolicy(env)) if name == "teacher" else make_reference(name)
                  for name in resolve_references(config)}
    policies = {**references, "dobnet": net.policy, "quantized_oq_aq": qnet.with_hidden(None).policy,
                "quantized": qnet.policy}
    if axis_machine_path is not None:
        from torchrl_a2.core.checkpoint import checkpoint_kind, load

        policies[EXPLAINED_KINDS[checkpoint_kind(axis_machine_path)]] = load(axis_machine_path, device=device).policy
    summaries, per_episode, examples = {}, {}, {}
    for name, policy in tqdm(policies.items(), desc="evaluate", disable=not progress):
        res = evaluate(policy, platform_cfg, episodes=episodes, seed=seed,
                       return_trajectories=name in ("dobnet", "quantized"), device=device)
        summaries[name] = {"label": POLICY_LABELS[name], **res.summary()}
        per_episode[name] = {"reward": res.reward, "regulation_error": res.regulation_error}
        if res.rollout is not None:
            td = res.rollout[:example_episodes]
            examples[name] = {"states": state_trajectory(td), "action": td["action"], "disturbance": td["disturbance"]}
    out_dir.mkdir(parents=True, exist_ok=True)
    save_torch(out_dir / "episodes.pt",
               {"per_episode": per_episode, "examples": examples, "episodes": episodes, "seed": seed})
    atomic_write_json(out_dir / "metrics.json", {"schema_version": SCHEMA_VERSION, "episodes": episodes, "seed": seed,
                                                 "policies": summaries})
    return summaries
