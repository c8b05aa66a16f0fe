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


def resolve_policy(name: str, env=None):
    """A policy by name (``zero``, ``pd``, ``dob-pd``, ``dob-pd-lead``, ``teacher``, or a shipped net: ``dobnet``,
    ``quantized``, ``coarse``) or checkpoint path.

    ``teacher`` needs ``env`` (it reads the env's true disturbance).
    """
    from torchrl_a2.controllers import make_reference

    if name in ("zero", "pd", "dob-pd", "dob-pd-lead"):
        return make_reference(name)
    if name == "teacher":
        from torchrl_a2.training.teacher import TeacherPolicy
        return TeacherPolicy(env)
    from torchrl_a2.pretrained import load_pretrained
    from torchrl_a2.pretrained import PRETRAINED
    if name in PRETRAINED:
        return load_pretrained(name).policy
    path = Path(name)
    if not path.exists():
        raise ValueError(f"policy {name!r} is neither a known name ({', '.join(REFERENCES + tuple(PRETRAINED))}) "
                         f"nor an existing checkpoint file")
    from torchrl_a2.checkpoint import CheckpointError, load_checkpoint
    kind = load_checkpoint(path)["kind"]
    if kind == "dobnet":
        from torchrl_a2.modules import load_dobnet
        return load_dobnet(path)[0].policy
    if kind == "quantized_dobnet":
        from torchrl_a2.quantized import load_quantized
        return load_quantized(path)[0].policy
    if kind == "hybrid_controller":
        from torchrl_a2.hybrid import load_hybrid
        return load_hybrid(path)
    if kind == "axis_moore_net":
        from torchrl_a2.modules import load_axis_machine
        return load_axis_machine(path)[0].policy
    raise CheckpointError(f"{path} holds a {kind!r} checkpoint, not a policy")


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
    device = _device(args)
    rows = {}
    for name in args.policy:
        policy = (lambda env: resolve_policy("teacher", env)) if name == "teacher" else resolve_policy(name)
        rows[name] = evaluate(policy, episodes=args.episodes, seed=args.seed, device=device).summary()
    if args.json == "-":  # the JSON alone on stdout, for pipes
        import json
        print(json.dumps(rows, indent=1))
        return 0
    print(format_table(rows), end="")
    if args.json:
        from torchrl_a2.checkpoint import atomic_write_json
        atomic_write_json(args.json, rows)
        print(f"wrote {args.json}")
    return 0


def _device(args):
    """``--device`` resolved (a bad value or a missing GPU: exit 2 before any work)."""
    from torchrl_a2.devices import resolve_device
    return resolve_device(args.device)


def _load_config(args) -> dict:
    from torchrl_a2.pipeline import load_config
    return load_config(getattr(args, "preset", None), getattr(args, "config", None))


def _cmd_train(args) -> int:
    import torch
    from torchrl_a2.training.recipes import train_dobnet

    torch.set_num_threads(1)
    from torchrl_a2.pipeline import apply_run_seed, validate_config

    preset = _load_config(args)
    if args.seed is not None:
        preset["seed"] = args.seed
    validate_config({**preset, "source": "cli"})  # a bad option is refused before anything is written
    device = _device(args)
    _, metrics = train_dobnet(apply_run_seed(preset), args.out, logger=args.logger, progress=not args.no_progress,
                              device=device)
    ev = metrics["evaluation"]
    print(f"wrote {Path(args.out) / 'dobnet.pt'}: mean R {ev['regulation_error']['mean']:.3f}, "
          f"mean reward {ev['reward']['mean']:.1f} on {ev['episodes']} episodes")
    return 0


def _cmd_stage(stage: str):
    def run(args) -> int:
        import json

        import torch
        from torchrl_a2 import pipeline

        torch.set_num_threads(1)
        if stage == "report":
            print(f"wrote {pipeline.rebuild_report(args.run_dir)}")
            return 0
        logger = None if getattr(args, "logger", "none") == "none" else args.logger
        if stage == "pipeline":
            config = (_load_config(args) if (args.config or args.preset)
                      else pipeline.default_config(args.explain or pipeline.DEFAULT_EXPLAIN))
        else:
            config = {**_load_config(args), "source": "cli"}
        if args.seed is not None:
            config["seed"] = args.seed
        if getattr(args, "explain", None) is not None:
            config["explain"] = args.explain
        device = _device(args)
        if stage == "pipeline":
            pipeline.run_pipeline(args.out, config, force=args.force, logger=logger, progress=not args.no_progress,
                                  device=device)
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
        return 0
    return run


def _cmd_sweep(args) -> int:
    from torchrl_a2.sweep import load_sweep, require_ray, run_sweep

    sweep = load_sweep(args.config)  # a wrong grid is refused before Ray starts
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
    from torchrl_a2.pretrained import EXPLAINABLE_PRETRAINED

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

    def seed_option(p):
        p.add_argument("--seed", type=int, default=None,
                       help="run seed (default: the config's, 0): shifts every training and recording seed; "
                            "the evaluation episodes stay fixed")

    p = add("train", "train a DOB-net (step one)")
    p.add_argument("--out", required=True, help="run directory")
    common(p)
    p.set_defaults(func=_cmd_train)

    p = add("quantize", "steps two to four: OQ/AQ, finetuning, HQ")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--checkpoint", help="DOB-net checkpoint (default: the shipped one)")
    p.add_argument("--force", action="store_true", help="redo the stage if its artifacts exist")
    common(p)
    p.set_defaults(func=_cmd_stage("quantize"))

    p = add("extract", "Moore machine, minimization, key machine, cycles")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--checkpoint", help="quantized DOB-net or per-axis Moore machine network checkpoint, or a shipped "
                                        "name: quantized (the default), coarse (coarse codes learned in the loop) or "
                                        "axis_machine (the per-axis Moore machine network)")
    p.add_argument("--force", action="store_true", help="redo the stage if its artifacts exist")
    common(p, logger=False)  # nothing is trained: there is nothing to log
    p.set_defaults(func=_cmd_stage("extract"))

    p = add("hybrid", "the hybrid controller read off the DOB-net: modes, switching, feedback per mode")
    p.add_argument("--out", required=True, help="run directory")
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

    p = add("report", "rebuild report.md of a run directory from its artifacts")
    p.add_argument("run_dir")
    p.set_defaults(func=_cmd_stage("report"))

    p = add("pipeline", "the whole method over a run directory")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--preset", default=None, choices=available_presets(),
                   help="retrain from scratch with this preset; without one: start from the shipped nets")
    p.add_argument("--config", help="a JSON config file")
    p.add_argument("--explain", default=None, choices=EXPLAINABLE_PRETRAINED,
                   help="the shipped net a run from the shipped nets explains: axis_machine (the default: the "
                        "per-axis Moore machine network, a machine that can be checked), quantized (the near-lossless "
                        "quantized DOB-net) or coarse (a quantized DOB-net whose codes repeat)")
    p.add_argument("--logger", default="csv", choices=LOGGERS, help="TorchRL logger of the training stages")
    p.add_argument("--force", action="store_true", help="redo stages whose artifacts exist")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    seed_option(p)
    device_option(p)
    p.set_defaults(func=_cmd_stage("pipeline"))
    return parser


def main(argv: list[str] | None = None) -> int:
    from torchrl_a2.artifacts import ArtifactError
    from torchrl_a2.pipeline import MissingStageOutput

    args = build_parser().parse_args(argv)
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
