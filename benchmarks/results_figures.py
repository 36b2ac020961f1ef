"""Combined paper reliability diagrams of the benchmark sweep (docs/results.md figures).

Reads ``OUT/<run>/s<seed>/eval/<method>_<split>/results.json`` (``paper_bins``: the paper's
10 bins of per-scan min-max uncertainty, averaged over scans) and draws, per domain and split,
the precision of every bin for each (run, method) against the paper's expected precision
1.0, 0.9, ..., 0.1 (the diagonal). Prints the rows drawn and writes one PNG per figure.

    python benchmarks/results_figures.py --sweep runs/sweep --out docs/figures
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

ROWS = {
    "seg": [("seg_se", "se"), ("seg_se", "temp_scaling"), ("seg_mcd", "mcd"),
            ("seg_aux_error", "aux_error"), ("seg_cue_2stage", "cue"),
            ("seg_cue_plus_2stage", "cue_plus"), ("seg_cue_plus_summed_2stage", "cue_plus_summed"),
            ("seg_cue_plus_joint", "cue_plus"), ("seg_se", "rg")],
    "feat": [("feat_cue_long", "cue"), ("feat_cue_plus_long_2stage", "cue_plus"),
             ("feat_cue_plus_summed_long_2stage", "cue_plus_summed"), ("feat_cue_long", "rg")],
}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sweep", default="runs/sweep", help="the sweep's output directory")
    p.add_argument("--out", default="docs/figures", help="where the PNGs go")
    p.add_argument("--seed", type=int, default=0, help="which seed's evaluations to draw")
    p.add_argument("--splits", nargs="+", default=["test", "test_shifted"])
    args = p.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sweep, out = Path(args.sweep), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for domain in ("outdoor", "indoor"):
        for task, rows in ROWS.items():
            fig, axes = plt.subplots(1, len(args.splits), figsize=(5.2 * len(args.splits), 4.4),
                                     squeeze=False)
            drawn = 0
            for ax, split in zip(axes[0], args.splits):
                ax.plot([1.0, 0.1], [1.0, 0.1], color="0.6", lw=1, ls="--", label="expected")
                for run, method in rows:
                    res = (sweep / f"{domain}_{run}" / f"s{args.seed}" / "eval"
                           / f"{method}_{split}" / "results.json")
                    if not res.is_file():
                        continue
                    doc = json.loads(res.read_text())
                    bins = doc.get("paper_bins")
                    if not bins:
                        continue
                    met = doc["metrics"]
                    ece = met.get("paper_ece", met.get("registration_ece", float("nan")))
                    label = f"{method}{' (joint)' if 'joint' in run else ''}: {ece:.3f}"
                    ax.plot(bins["expected"], bins["accuracy"], marker="o", ms=3, label=label)
                    drawn += 1
                    print(f"{domain} {task} {split}: {run} / {method} paper-ECE {ece:.3f}")
                ax.set_xlim(1.02, 0.08)
                ax.set_ylim(0, 1.02)
                ax.set_xlabel("expected precision (1 - normalised uncertainty bin)")
                ax.set_ylabel("precision" if task == "seg" else "hit ratio")
                ax.set_title(f"{domain} {'segmentation' if task == 'seg' else 'features'}, "
                             f"{split}, seed {args.seed}")
                ax.legend(fontsize=7, title="paper-ECE", title_fontsize=7)
            if drawn:
                path = out / f"results_{domain}_{task}_paper_reliability.png"
                fig.tight_layout()
                fig.savefig(path, dpi=90)
                print(f"wrote {path}")
            plt.close(fig)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
