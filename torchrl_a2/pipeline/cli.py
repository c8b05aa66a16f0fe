"""``torchrl-a2``: train, quantize, extract, hybrid, evaluate, report, the whole pipeline and sweeps of it.

Exit codes: 0 success; 2 the command line or the config is wrong (unknown names, bad values, a
path that does not exist); 1 the work failed (a file that cannot be used: damaged, refused or of
the wrong kind; a missing optional package; a stage that failed).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main", "build_parser", "resolve_policy", "format_table"]

REFERENCES = ("zero", "pd", "dob-pd", "dob-pd-lead", "teacher")
#: The checkpoint kinds ``--policy PATH`` runs on the platform (loaded by :func:`torchrl_a2.core.checkpoint.load`).
PLATFORM_POLICY_KINDS = ("dobnet", "quantized_dobnet", "hybrid_controller", "axis_moore_net", "hybrid_moore_net")


def resolve_policy(name: str, env=None):
    """A policy by name (``zero``, ``pd``, ``dob-pd``, ``dob-pd-lead``, ``teacher``, or a shipped net: ``dobnet``,
    ``quantized``, ``coarse``) or checkpoint path.

    ``teacher`` needs ``env`` (it reads the env's true disturbance).
    """
    from torchrl_a2.controllers import make_reference

    if name in ("zero", "pd", "dob-pd", "dob-pd-lead"):
        return make_reference(name)
    if name == "teacher":
        from torchrl_a2.controllers.teacher import TeacherPolicy
        return TeacherPolicy(env)
    from torchrl_a2.core.pretrained import load_pretrained
    from torchrl_a2.core.pretrained import PRETRAINED, RECURRENT_PRETRAINED
    if name in RECURRENT_PRETRAINED:
        raise ValueError(f"{name!r} is a policy of another task, not of the platform: explain it with "
                         f"torchrl-a2 explain --policy {name} (docs/explain.md)")
    if name in PRETRAINED:
        return load_pretrained(name).policy
    path = Path(name)
    if not path.exists():
        raise ValueError(f"policy {name!r} is neither a known name ({', '.join(REFERENCES + tuple(PRETRAINED))}) "
                         f"nor an existing checkpoint file")
    from torchrl_a2.core.checkpoint import CheckpointError, checkpoint_kind, load
    kind = checkpoint_kind(path)
    if kind not in PLATFORM_POLICY_KINDS:
        raise CheckpointError(f"{path} holds a {kind!r} checkpoint, not a policy")
    module = load(path)
    return module if kind == "hybrid_controller" else module.policy  # a hybrid controller is its own policy


def format_table(rows: dict[str, dict]) -> str:
    """Markdown table of evaluation summaries keyed by policy name."""
    head = "| policy | episodes | mean R | median R | R q10-q90 | mean reward | median reward |\n"
    head += "| --- | ---: | ---: | ---: | ---: | ---: | ---: |\n"
    for name, s in rows.items():
        r, w = s["regulation_error"], s["reward"]
        head += (f"| {name} | {s['episodes']} | {r['mean']:.3f} | {r['median']:.3f} | {r['q10']:.2f}-{r['q90']:.2f} "
                 f"| {w['mean']:.1f} | {w['median']:.1f} |\n")
    return head


def _cmd_evaluate(args) -> int:
    import torch
    from torchrl_a2.evaluation import evaluate

    torch.set_num_threads(1)
    if args.json and args.json != "-":  # a path that cannot be written is refused before the evaluation runs
        from torchrl_a2.pipeline import check_output_file
        check_output_file(args.json, "--json")
    device = _device(args)
    rows = {}
    for name in args.policy:
        policy = (lambda env: resolve_policy("teacher", env)) if name == "teacher" else resolve_policy(name)
        rows[name] = evaluate(policy, episodes=args.episodes, seed=args.seed, device=device,
                              progress=not args.no_progress and args.json != "-").summary()
    if args.json == "-":  # the JSON alone on stdout, for pipes
        import json
        print(json.dumps(rows, indent=1))
        return 0
    print(format_table(rows), end="")
    if args.json:
        from torchrl_a2.core.checkpoint import atomic_write_json
        atomic_write_json(args.json, rows)
        print(f"wrote {args.json}")
    return 0


def _device(args):
    """``--device`` resolved (a bad value or a missing GPU: exit 2 before any work)."""
    from torchrl_a2.core.devices import resolve_device
    return resolve_device(args.device)


def _load_config(args) -> dict:
    from torchrl_a2.pipeline import load_config
    return load_config(getattr(args, "preset", None), getattr(args, "config", None))


def _resolved(args, config: dict) -> dict:
    """``config`` with ``--seed`` and every ``--set`` applied (a wrong path or type: ``ValueError``, exit 2)."""
    from torchrl_a2.presets.overrides import apply_overrides

    if args.seed is not None:
        config = {**config, "seed": args.seed}
    return apply_overrides(config, getattr(args, "overrides", None) or [])


def _print_config(config: dict) -> int:
    """``--print-config``: the resolved config, checked, as JSON on stdout; nothing runs."""
    import json

    from torchrl_a2.pipeline import validate_config

    validate_config(config)
    print(json.dumps(config, indent=2))
    return 0


def _cmd_train(args) -> int:
    import torch
    from torchrl_a2.training.recipes import train_dobnet

    torch.set_num_threads(1)
    from torchrl_a2.pipeline import apply_run_seed, validate_config

    preset = _resolved(args, _load_config(args))
    if args.print_config:
        return _print_config(preset)
    validate_config({**preset, "source": "cli"})  # a bad option is refused before anything is written
    from torchrl_a2.core.artifacts import DirectoryLock
    from torchrl_a2.pipeline import check_output_directory

    # --out: new, empty, or a training directory (which resumes); a file, a directory of something
    # else or a symlink out of it is refused before anything is written.
    check_output_directory(args.out, "training directory (dobnet.pt, logs, *_state.pt)", _train_entry)
    device = _device(args)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    lock = DirectoryLock(args.out).acquire()  # one training at a time in a directory (the second refused)
    try:
        check_output_directory(args.out, "training directory (dobnet.pt, logs, *_state.pt)", _train_entry)
        _, metrics = train_dobnet(apply_run_seed(preset), args.out, logger=args.logger,
                                  progress=not args.no_progress, device=device)
    finally:
        lock.release()
    ev = metrics["evaluation"]
    print(f"wrote {Path(args.out) / 'dobnet.pt'}: mean R {ev['regulation_error']['mean']:.3f}, "
          f"mean reward {ev['reward']['mean']:.1f} on {ev['episodes']} episodes")
    return 0


def _train_entry(name: str) -> bool:
    """Whether an entry of a directory is one ``torchrl-a2 train --out`` writes."""
    from torchrl_a2.pipeline import TRAIN_ENTRIES
    return name in TRAIN_ENTRIES or name.endswith("_state.pt")


def _stage_config(args, stage: str) -> dict:
    """The config a stage command runs: the preset or file (``pipeline`` without either: its embedded
    default), then ``--explain``, ``--seed`` and ``--set``."""
    from torchrl_a2.pipeline import stages as pipeline

    if stage == "pipeline":
        config = (_load_config(args) if (args.config or args.preset)
                  else pipeline.default_config(args.explain or pipeline.DEFAULT_EXPLAIN))
    else:
        config = {**_load_config(args), "source": "cli"}
    if getattr(args, "explain", None) is not None:
        config["explain"] = args.explain
    return _resolved(args, config)


def _jobs(text: str) -> int:
    """``--jobs``: 1 or 2 (more stages than two never run at once)."""
    import argparse

    if text not in ("1", "2"):
        raise argparse.ArgumentTypeError(f"must be 1 or 2, got {text!r}")
    return int(text)


def _cmd_stage(stage: str):
    def run(args) -> int:
        import json

        import torch
        from torchrl_a2.pipeline import stages as pipeline

        torch.set_num_threads(1)
        if stage == "report":
            print(f"wrote {pipeline.rebuild_report(args.run_dir)}")
            return 0
        logger = None if getattr(args, "logger", "none") == "none" else args.logger
        config = _stage_config(args, stage)
        if args.print_config:
            return _print_config(config)
        device = _device(args)
        if stage == "pipeline":
            pipeline.run_pipeline(args.out, config, force=args.force, logger=logger, progress=not args.no_progress,
                                  device=device, jobs=args.jobs)
            _print_warnings(Path(args.out) / "machine" / "summary.json")
            return 0
        out = pipeline.run_stage(stage, config, args.out, args.checkpoint, force=args.force, logger=logger,
                                 progress=not args.no_progress, device=device)
        if stage == "quantize":
            print(f"wrote {out}")
        elif stage == "hybrid":
            summary = json.loads(out.read_text())
            print(f"wrote {out}: mean R {summary['regulation_error']['mean']:.3f}, mean reward "
                  f"{summary['reward']['mean']:.1f} on {summary['episodes']} episodes, "
                  f"{summary['parameters']['hybrid']} parameters")
        else:
            print(json.dumps(json.loads(out.read_text()).get("sizes", {}), indent=2))
            _print_warnings(out)
        return 0
    return run


def _print_warnings(summary_path: Path) -> None:
    """The ``warnings`` of an extraction's ``summary.json`` (e.g. a machine that is only a tree of its
    recording), each on stderr as ``warning: ...``; nothing for a summary without any (a previous
    release's too) or where there is none."""
    import json

    if not summary_path.is_file():
        return
    try:
        warnings = json.loads(summary_path.read_text()).get("warnings", [])
    except (ValueError, AttributeError):  # the stage wrote it just now; a damaged one is the report's to refuse
        return
    for warning in warnings if isinstance(warnings, list) else []:
        print(f"warning: {warning}", file=sys.stderr)


def _factory(spec: str, what: str):
    """``module:factory`` called with no arguments (the user's own code, imported as Python imports it)."""
    import importlib

    module, _, name = spec.partition(":")
    if not module or not name:
        raise ValueError(f"--{what} {spec!r}: expected module:factory (e.g. mypkg.policies:make_policy)")
    try:
        factory = getattr(importlib.import_module(module), name)
    except AttributeError as err:
        raise ValueError(f"--{what} {spec!r}: module {module!r} has no {name!r}") from err
    return factory()


#: The checkpoint kinds explained as their own code source on the platform (``--env platform``).
PLATFORM_KINDS = ("quantized_dobnet", "axis_moore_net", "hybrid_moore_net")


def _platform_checkpoint(spec: str):
    """The checkpoint of a platform net ``spec`` names (a shipped name or a file of its kind), or None."""
    from torchrl_a2.core import pretrained
    from torchrl_a2.core.checkpoint import checkpoint_kind

    if spec in pretrained.EXPLAINABLE_PRETRAINED and not Path(spec).exists():  # a file of that name wins
        return pretrained.pretrained_path(spec)
    if ":" not in spec and Path(spec).is_file():
        kind = checkpoint_kind(spec)
        if kind not in PLATFORM_KINDS:
            raise ValueError(f"--policy {spec}: a {kind!r} checkpoint; a checkpoint explained as its own source is "
                             f"one of {', '.join(PLATFORM_KINDS)}")
        return Path(spec)
    return None


def _explain_inputs(args):
    """``(policy, env, source)``: a platform net comes as its own code source on the platform's episodes."""
    from torchrl_a2.core import pretrained

    checkpoint = _platform_checkpoint(args.policy)
    if checkpoint is not None:
        if args.env not in (None, "platform"):
            raise ValueError(f"--policy {args.policy}: a platform net is explained on the platform's fixed-seed "
                             f"episodes (--env platform), not on {args.env!r}")
        from torchrl_a2.envs import PlatformConfig
        from torchrl_a2.explain.platform import platform_source

        platform = PlatformConfig()
        source = platform_source(checkpoint, platform)
        return source.policy, platform, source
    RECURRENT_POLICIES = pretrained.RECURRENT_PRETRAINED
    if args.policy in RECURRENT_POLICIES:
        policy = pretrained.load_pretrained(args.policy)
    elif ":" in args.policy:
        policy = _factory(args.policy, "policy")
    else:
        raise ValueError(f"--policy {args.policy!r}: expected a shipped policy ({', '.join(RECURRENT_POLICIES)}), "
                         f"a platform net ({', '.join(pretrained.EXPLAINABLE_PRETRAINED)} or a checkpoint of its kind) "
                         "or module:factory")
    if args.env in (None, "platform"):
        raise ValueError(f"--policy {args.policy}: give --env (a gymnasium id or module:factory); --env platform "
                         "is for the package's platform nets")
    if ":" in args.env:
        env = _factory(args.env, "env")
    else:
        from torchrl.envs import GymEnv
        env = GymEnv(args.env)
    return policy, env, None


def _explain_config(args):
    """ExplainConfig from the flags and every ``--set`` (a field's type is the default value's)."""
    from torchrl_a2.explain import ExplainConfig

    return override_explain_config(ExplainConfig(), getattr(args, "overrides", None) or [], route=args.route,
                                   episodes=args.episodes, seed=args.seed, max_steps=args.max_steps)


def override_explain_config(config, overrides, **fields):
    """``config`` (an :class:`~torchrl_a2.explain.ExplainConfig`) with ``fields`` and then each
    ``PATH=VALUE`` of ``overrides`` applied, as ``torchrl-a2 explain --set`` does (a field's type is
    its value's); the result is checked once, whole."""
    from dataclasses import replace

    from torchrl_a2.explain import ExplainConfig, ImitationConfig, QuantizeConfig, TaskFinetuneConfig
    from torchrl_a2.modules.moore_net import MooreMachineNetConfig
    from torchrl_a2.presets.overrides import parse_override

    d = {**config.to_dict(), **fields}
    for text in overrides:
        keys, value = parse_override(text)
        node = d
        for k in keys[:-1]:
            node = node.get(k) if isinstance(node, dict) else None
        if not isinstance(node, dict) or keys[-1] not in node:
            raise ValueError(f"--set {text}: no field {'.'.join(keys)!r} in the explain config")
        old = node[keys[-1]]
        if isinstance(old, tuple) and isinstance(value, list):
            value = tuple(value)
        if old is not None and not isinstance(value, type(old)) and not (isinstance(old, float) and isinstance(value, int)):
            raise ValueError(f"--set {text}: {'.'.join(keys)} expects {type(old).__name__}, got {value!r}")
        node[keys[-1]] = value
    nested = ("net", "imitation", "finetune", "quantize")
    return replace(ExplainConfig(**{k: v for k, v in d.items() if k not in nested}),
                   net=MooreMachineNetConfig(**d["net"]), imitation=ImitationConfig(**d["imitation"]),
                   finetune=TaskFinetuneConfig(**d["finetune"]), quantize=QuantizeConfig(**d["quantize"]))


def _cmd_explain(args) -> int:
    import json

    import torch
    from torchrl_a2.explain import Explanation, explain

    torch.set_num_threads(1)  # small nets on few cores, as the other commands: 3-4x faster on 2 busy ones
    config = _explain_config(args)
    if args.print_config:
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    out = Path(args.out)
    record = out / "explanation.json"
    if record.exists():
        from torchrl_a2.core.artifacts import read_json

        old = read_json(record, "explanation").get("summary", {}).get("config") or {}
        new = json.loads(json.dumps(config.to_dict()))  # tuples as the saved JSON holds them: lists
        if old == new:
            print(f"[torchrl-a2] {out} holds this explanation already (same config): nothing to do")
            return 0
        diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        raise ValueError(f"{out} holds an explanation of another config (differs in {diff}); choose another --out")
    Explanation.check_directory(out)  # a folder holding anything else is refused before any training
    policy, env, source = _explain_inputs(args)
    ex = explain(policy, env, config, source=source, progress=not args.no_progress)
    ex.save(out)
    print(json.dumps({"sizes": ex.summary["sizes"], "fidelity": ex.fidelity}, indent=2))
    for w in ex.summary.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    print(f"[torchrl-a2] explanation written to {out} (report: {out / 'report.md'})")
    return 0


def _cmd_sweep(args) -> int:
    from torchrl_a2.pipeline.sweep import check_sweep_directory, load_sweep, require_ray, run_sweep

    sweep = load_sweep(args.config)  # a wrong grid is refused before Ray starts
    check_sweep_directory(args.out, sweep)  # and so is a wrong --out
    require_ray()
    path = run_sweep(sweep, args.out, address=args.address, num_cpus=args.num_cpus, progress=not args.no_progress)
    print((Path(args.out) / "summary.md").read_text(), end="")
    print(f"wrote {path}")
    return 0


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, unless it has none or its help already says it."""

    def _get_help_string(self, action):
        if action.default in (None, False) or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


#: The preset every command defaults to (``pipeline`` without one starts from the shipped nets).
DEFAULT_PRESET = "quick"
LOGGERS = ["csv", "tensorboard", "wandb", "mlflow", "none"]


def build_parser() -> argparse.ArgumentParser:
    from torchrl_a2 import __version__
    from torchrl_a2.presets import available_presets
    from torchrl_a2.core.pretrained import EXPLAINABLE_PRETRAINED

    fmt = _HelpFormatter
    parser = argparse.ArgumentParser(prog="torchrl-a2", description=__doc__.splitlines()[0], formatter_class=fmt)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    def add(name, help):
        return sub.add_parser(name, help=help, description=help, formatter_class=fmt)

    def device_option(p):
        p.add_argument("--device", default="cpu", metavar="{cpu,auto,cuda,cuda:N}",
                       help="where envs, nets and recorded codes live; auto: CUDA when present. "
                            "Results on cpu are the reference (default: cpu)")

    p = add("evaluate", "evaluate policies on fixed-seed episodes")
    p.add_argument("--policy", nargs="+", default=["pd", "dob-pd"],
                   help="zero, pd, dob-pd, dob-pd-lead (tuned, with lead), teacher, dobnet, quantized, "
                        "or a checkpoint path (a DOB-net, quantized DOB-net or hybrid controller; several allowed)")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="also write the summaries to this JSON file; '-' writes only the JSON, to stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    device_option(p)
    p.set_defaults(func=_cmd_evaluate)

    def common(p, logger=True):
        p.add_argument("--preset", default=DEFAULT_PRESET, choices=available_presets(), help="embedded preset")
        p.add_argument("--config", help="a JSON config file (replaces --preset)")
        if logger:
            p.add_argument("--logger", default="csv", choices=LOGGERS, help="TorchRL logger of the training")
        p.add_argument("--no-progress", action="store_true", help="no progress bars")
        seed_option(p)
        device_option(p)
        config_options(p)

    def out_option(p):
        p.add_argument("--out", help="run directory (required unless --print-config)")

    def config_options(p):
        p.add_argument("--set", dest="overrides", action="append", default=None, metavar="PATH=VALUE",
                       help="override one field of the resolved config: a dotted path and a JSON value, e.g. "
                            "--set train.backprop.lr=3e-4 (repeatable; checked against the field's type)")
        p.add_argument("--print-config", action="store_true",
                       help="print the resolved config (preset or file, --seed, --set) as JSON and exit")

    def seed_option(p):
        p.add_argument("--seed", type=int, default=None,
                       help="run seed (default: the config's, 0): shifts every training and recording seed; "
                            "the evaluation episodes stay fixed")

    p = add("train", "train a DOB-net (step one)")
    out_option(p)
    common(p)
    p.set_defaults(func=_cmd_train)

    p = add("quantize", "steps two to four: OQ/AQ, finetuning, HQ")
    out_option(p)
    p.add_argument("--checkpoint", help="DOB-net checkpoint (default: the shipped one)")
    p.add_argument("--force", action="store_true", help="redo the stage if its artifacts exist")
    common(p)
    p.set_defaults(func=_cmd_stage("quantize"))

    p = add("extract", "Moore machine, minimization, key machine, cycles")
    out_option(p)
    p.add_argument("--checkpoint", help="quantized DOB-net or per-axis Moore machine network checkpoint, or a shipped "
                                        "name: quantized (the default), coarse (coarse codes learned in the loop) or "
                                        "axis_machine (the per-axis Moore machine network)")
    p.add_argument("--force", action="store_true", help="redo the stage if its artifacts exist")
    common(p, logger=False)  # nothing is trained: there is nothing to log
    p.set_defaults(func=_cmd_stage("extract"))

    p = add("hybrid", "the hybrid controller read off the DOB-net: modes, switching, feedback per mode")
    out_option(p)
    p.add_argument("--checkpoint", help="DOB-net checkpoint (default: the shipped one)")
    p.add_argument("--force", action="store_true", help="redo the stage if its artifacts exist")
    common(p, logger=False)  # nothing is trained by gradient: there is nothing to log
    p.set_defaults(func=_cmd_stage("hybrid"))

    p = add("sweep", "a grid of pipeline configurations as Ray tasks (needs torchrl-a2[distributed])")
    p.add_argument("--config", required=True, help="sweep file: {\"base\": config, \"grid\": {option: [values]}}")
    p.add_argument("--out", required=True, help="sweep directory (one run directory per configuration)")
    p.add_argument("--address", help="an existing Ray cluster (e.g. auto, ray://host:10001); default: a local one")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray cluster (default: all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_sweep)

    p = add("explain", "explain any recurrent TorchRL policy: a Moore machine network imitating it, its minimized "
                       "and key machines, run alone on held-out episodes beside the policy")
    p.add_argument("--policy", required=True, help="a shipped recurrent policy (see torchrl_a2.core.pretrained), "
                                                   "module:factory returning a TorchRL policy, or one of the "
                                                   "package's platform nets: a shipped name (axis_machine, "
                                                   "hybrid_machine, quantized, coarse) or a checkpoint of its kind, "
                                                   "explained as its own code source")
    p.add_argument("--env", default=None, help="a gymnasium id (run as torchrl's GymEnv), module:factory returning "
                                               "a TorchRL env, or 'platform' (the platform's fixed-seed episodes: "
                                               "the default, and the only env, of a platform net)")
    out_option(p)
    p.add_argument("--route", default="machine_net", choices=["machine_net", "quantize"],
                   help="where the codes come from: machine_net (a Moore machine network imitating the policy) or "
                        "quantize (the policy itself with OQ and HQ inserted, finetuned; a GRU policy)")
    p.add_argument("--episodes", type=int, default=200, help="episodes recorded for the machine")
    p.add_argument("--seed", type=int, default=0, help="seeds training, recording (+10000) and fidelity (+20000)")
    p.add_argument("--max-steps", type=int, default=1000, help="the step cap of an episode")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    config_options(p)
    p.set_defaults(func=_cmd_explain)

    p = add("report", "rebuild report.md of a run directory from its artifacts")
    p.add_argument("run_dir")
    p.set_defaults(func=_cmd_stage("report"))

    p = add("pipeline", "the whole method over a run directory")
    out_option(p)
    p.add_argument("--preset", default=None, choices=available_presets(),
                   help="retrain from scratch with this preset; without one: start from the shipped nets")
    p.add_argument("--config", help="a JSON config file")
    p.add_argument("--explain", default=None, choices=EXPLAINABLE_PRETRAINED,
                   help="the shipped net a run from the shipped nets explains: hybrid_machine (the default: the "
                        "per-axis hybrid Moore machine network, whose machine switches the hybrid controller's modes), "
                        "axis_machine (the per-axis Moore machine network of 27 action levels), quantized (the "
                        "near-lossless quantized DOB-net) or coarse (a quantized DOB-net whose codes repeat)")
    p.add_argument("--logger", default="csv", choices=LOGGERS, help="TorchRL logger of the training stages")
    p.add_argument("--force", action="store_true", help="redo stages whose artifacts exist")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--jobs", type=_jobs, default=None,
                   help="stages run at once (default: 2 on 2 cores or more, else 1): quantize beside machine_net "
                        "and evaluate beside extract, with the same outputs as one after the other")
    seed_option(p)
    device_option(p)
    config_options(p)
    p.set_defaults(func=_cmd_stage("pipeline"))
    return parser


def main(argv: list[str] | None = None) -> int:
    from torchrl_a2.core.artifacts import ArtifactError
    from torchrl_a2.pipeline import MissingStageOutput

    parser = build_parser()
    args = parser.parse_args(argv)
    if hasattr(args, "print_config") and not args.print_config and not args.out:
        parser.error(f"{args.command}: the following arguments are required: --out")
    try:
        if getattr(args, "logger", None):
            from torchrl_a2.training.common import check_logger
            check_logger(args.logger)  # a missing extra is named before any work
        return args.func(args)
    except MissingStageOutput as err:  # an earlier stage has not run: the work cannot go on
        print(f"error: {err}", file=sys.stderr)
        return 1
    except FileNotFoundError as err:  # a path on the command line or in the config that does not exist
        print(f"error: {err}", file=sys.stderr)
        return 2
    except ArtifactError as err:  # a file that cannot be used (damaged, refused, wrong kind)
        print(f"error: {err}", file=sys.stderr)
        return 1
    except ValueError as err:  # a bad name, option or config value
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (ImportError, OSError, RuntimeError) as err:  # a missing optional package, I/O, a failed stage
        print(f"error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
