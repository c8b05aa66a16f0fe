"""Plot the per-axis machine rungs of ``axis_machine_study.py``: quality against machine size and fidelity.

Left: the reduced machine's R when it runs alone on the held-out episodes, against its states, one
line per rung through the recorded-episode counts (400, 2,000, 4,000); the rung's network on the
same episodes is the dashed line of its colour. Right: the machine's action agreement with its
network on those episodes, against the recorded episodes. References (DOB+PD, with lead) in grey.

    python benchmarks/plot_axis_machine_study.py --out docs/figures/axis_machine_study.png \\
        "shipped=benchmarks/results/axis_machine_study.json" "8 digits, 27 levels=benchmarks/results/axis_machine_study_o8_a3.json"
"""
import argparse
import json
from pathlib import Path

from matplotlib.figure import Figure

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("rungs", nargs="+", help="name=axis_machine_study JSON")
parser.add_argument("--out", required=True, help="the PNG to write")
args = parser.parse_args()

fig = Figure(figsize=(10, 3.6))
ax1, ax2 = fig.subplots(1, 2)
references, recorded = {}, set()
for i, spec in enumerate(args.rungs):
    name, sep, path = spec.partition("=")
    if not sep:
        parser.error(f"a rung is name=path, got {spec!r}")
    study = json.loads(Path(path).read_text())
    if not study.get("fidelity"):
        parser.error(f"{path}: no 'fidelity' entries (run axis_machine_study.py with --fidelity-episodes)")
    colour = f"C{i}"
    recorded.update(f["recorded_episodes"] for f in study["fidelity"])
    rows = sorted(study["fidelity"], key=lambda f: f["recorded_episodes"])
    headline = study["headline"]["policies"]["axis machine"]["R"]
    ax1.plot([f["reduced_states"] for f in rows], [f["R"] for f in rows], "o-", color=colour,
             label=f"{name} (headline R {headline:.3f})")
    ax1.axhline(rows[0]["network_R"], color=colour, ls="--", lw=1)
    for f in rows:
        ax1.annotate(f"{f['recorded_episodes']}", (f["reduced_states"], f["R"]), fontsize=6,
                     textcoords="offset points", xytext=(3, 3))
    ax2.plot([f["recorded_episodes"] for f in rows], [100 * f["action_agreement"] for f in rows], "o-",
             color=colour)
    references.update({k: v["R"] for k, v in study["headline"]["policies"].items() if k.startswith("DOB+PD")})
for ref, value in references.items():
    ax1.axhline(value, color="grey", ls=":", lw=1)
    ax1.text(ax1.get_xlim()[0], value, f" {ref} (1000 headline episodes)", fontsize=7, va="bottom", ha="left")
ax1.set_xlabel("reduced machine states (labels: recorded episodes)")
ax1.set_ylabel("R of the machine alone, held-out episodes")
ax1.set_yscale("log")
ax1.set_yticks([1, 1.25, 1.5, 2, 3, 4], ["1", "1.25", "1.5", "2", "3", "4"])
ax1.minorticks_off()
ax2.set_xscale("log")
counts = sorted(recorded)
ax2.set_xticks(counts, [str(c) for c in counts])
ax2.minorticks_off()
ax2.set_xlabel("recorded episodes")
ax2.set_ylabel("action agreement with the network (%)")
ax2.legend(*ax1.get_legend_handles_labels(), fontsize=7, loc="lower right")
for ax in (ax1, ax2):
    ax.grid(alpha=0.3)
fig.savefig(args.out, dpi=110, bbox_inches="tight")
print(args.out)
