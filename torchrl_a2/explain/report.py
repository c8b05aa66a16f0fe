"""report.md of an :class:`~torchrl_a2.explain.Explanation`: reads it and writes text, computes nothing."""
from __future__ import annotations

__all__ = ["explanation_report"]


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _fidelity_lines(f: dict) -> list[str]:
    lo, hi = f.get("agreement_ci95", [None, None])
    return [
        "| held-out episodes | agreement (95% interval over episodes) | fallback | machine return | policy return | ratio |",
        "| ---: | --- | ---: | ---: | ---: | ---: |",
        f"| {f['episodes']} (seed {f['seed']}) | {_pct(f['agreement'])} ({_pct(lo)} to {_pct(hi)}) | "
        f"{_pct(f['fallback'])} | {f['machine_return']:.4g} | {f['policy_return']:.4g} | {f['return_ratio']:.3f} |",
    ]


#: Why the default route is the default (measured: docs/explain.md, "Two routes").
ROUTES_NOTE = ("`machine_net` is the default route: on the benchmark tasks (parity, masked CartPole, masked Pendulum, the "
               "DOB-net) its machine's worst return ratio was higher than the `quantize` route's (docs/explain.md, "
               "\"Two routes\"); `quantize` explains the policy's own layers, with its codes inserted.")


def explanation_report(explanation) -> str:
    """The markdown report: what was explained, how faithfully, the machine's sizes and key states."""
    s, f = explanation.summary, explanation.fidelity
    sizes, completion = s["sizes"], s.get("completion", {})
    lines = [f"# Explanation of {s.get('policy', 'a policy')}", "",
             f"Route: `{s['route']}` ({s.get('route_note', '')}). Env: {s.get('env', '?')}.", "", ROUTES_NOTE, "",
             "## How well the machine, run alone, reproduces the policy", "",
             *_fidelity_lines(f), "",
             "The machine acts alone in the env on episodes it was not extracted from; the policy runs "
             "alongside on the same observations, and a step agrees when both pick the same action "
             "(the same level of each continuous entry). A fallback is a step whose (state, observation "
             "code) pair the machine never saw.", ""]
    if s.get("memoryless"):
        lines += ["**Memoryless policy.** The policy has no recurrent state: its action depends on the current "
                  "observation alone, so it is explained as a memoryless machine, whose exact form has one state "
                  f"per action it emits (this machine: {sizes['reduced_states']} states, "
                  f"{s.get('actions_emitted', '?')} actions emitted).", ""]
    lines += ["## The machine", "",
              f"- recorded: {s['recorded_episodes']} episodes, {sizes['recorded_steps']} steps, "
              f"{sizes['raw_states']} raw states, {sizes['raw_observations']} observation codes",
              f"- completed by querying the source: {completion.get('queried_states', 0)} states and "
              f"{completion.get('queried_transitions', 0)} transitions added to the "
              f"{completion.get('recorded_transitions', 0)} recorded "
              f"({'complete' if completion.get('complete') else 'not complete'})",
              f"- minimized: {sizes['reduced_states']} states (lower bound {sizes['state_lower_bound']}, "
              f"{'proven minimal' if sizes['proven_minimal'] else 'not proven minimal'}), "
              f"{sizes['observation_groups']} observation groups",
              f"- key machine: {sizes['key_states']} key states (attention >= {s['threshold']:.0%} of "
              f"{s['key_episodes']} episodes); {s['cyclic_episodes']} of {s['key_episodes']} episodes converge "
              "to a cycle", ""]
    for w in s.get("warnings", []):
        lines += [f"> **Warning.** {w}", ""]
    lines += ["## Key states", "", explanation.key.key_state_table(markdown=True), "",
              "Diagram: `machine/kmmn.dot` (and `machine/kmmn.svg` where Graphviz is installed).", ""]
    t = s.get("timing", {})
    if t:
        lines += ["## Time", "", ", ".join(f"{k} {v:.1f} s" for k, v in t.items()), ""]
    return "\n".join(lines)
