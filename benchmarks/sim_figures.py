"""Figures and tables for docs/simulator.md: top-down renders coloured by label, the depth
camera's colour images beside their labels, class frequencies per split (from a dataset's
manifest), and generation speed.

Usage::

    python benchmarks/sim_figures.py --indoor /tmp/sim_indoor --outdoor /tmp/sim_outdoor \\
        --figures docs/figures --speed
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from cue_core.data.classes import IGNORE_LABEL, label_set  # noqa: E402
from cue_core.sim import DatasetConfig, SimDataset, generate_dataset  # noqa: E402


def render(root: Path, split: str, out: Path, title: str, n: int = 3) -> None:
    """Top-down (world x, y) scatter of ``n`` scans of ``split``, coloured by label."""
    ds = SimDataset(root, split)
    labels = label_set(ds.config.domain)
    fig, axes = plt.subplots(1, n, figsize=(5 * n, 5.4))
    seen: set[int] = set()
    for ax, k in zip(axes, np.linspace(0, len(ds) - 1, n).astype(int)):
        scan = ds[int(k)]
        ok = scan.valid()
        w = scan.world_xyz()[ok]
        lab = scan.label[ok]
        seen |= set(np.unique(lab).tolist())
        order = np.argsort(w[:, 2])  # higher points drawn on top
        colour = labels.colour_of(lab[order]) / 255.0
        colour[lab[order] == IGNORE_LABEL] = 0.6
        ax.scatter(w[order, 0], w[order, 1], c=colour, s=0.4 if ds.config.domain == "indoor"
                   else 0.2, linewidths=0)
        p = scan.pose[:3, 3]
        ax.plot(p[0], p[1], "k*", ms=10)
        if ds.config.domain == "outdoor":
            ax.set_xlim(p[0] - 30, p[0] + 30)
            ax.set_ylim(p[1] - 22, p[1] + 22)
        ax.set_aspect("equal")
        ax.set_title(f"{split} #{k}: {int(ok.sum())} points", fontsize=10)
        ax.tick_params(labelsize=7)
    handles = [Patch(color=labels.colours[i] / 255.0, label=labels.names[i])
               for i in sorted(seen) if i != IGNORE_LABEL]
    fig.legend(handles=handles, loc="lower center", ncol=10, fontsize=8, frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    fig.savefig(out, dpi=80)
    plt.close(fig)


def colour_views(root: Path, split: str, out: Path, title: str, n: int = 4) -> bool:
    """The colour image (top) and the label image (bottom) of ``n`` organized depth scans of
    ``split``; False (nothing written) when the scans have no colour."""
    ds = SimDataset(root, split)
    first = ds[0]
    if first.rgb is None or not first.organized:
        return False
    labels = label_set(ds.config.domain)
    fig, axes = plt.subplots(2, n, figsize=(3.2 * n, 5.2))
    for col, k in enumerate(np.linspace(0, len(ds) - 1, n).astype(int)):
        scan = ds[int(k)]
        h, w = scan.height, scan.width
        missing = ~scan.valid().reshape(h, w)
        rgb = scan.rgb.reshape(h, w, 3).copy()
        rgb[missing] = 1.0  # no depth return: no registered colour
        lab = scan.label.reshape(h, w)
        img = labels.colour_of(lab.ravel()).reshape(h, w, 3) / 255.0
        img[lab == IGNORE_LABEL] = 0.6
        img[missing] = 1.0
        axes[0, col].imshow(rgb)
        axes[1, col].imshow(img)
        axes[0, col].set_title(f"{split} #{k}", fontsize=9)
        for ax in axes[:, col]:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_ylabel("colour", fontsize=9)
    axes[1, 0].set_ylabel("labels", fontsize=9)
    fig.suptitle(f"{title}\n(white: no depth return; grey label: ignore)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.92))
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return True


def frequency_table(root: Path) -> str:
    """Markdown table: % of labelled points per class for each split."""
    manifest = json.loads((root / "manifest.json").read_text())
    splits = [s for s in ("train", "val", "test", "test_shifted")
              if manifest["splits"][s]["files"]]
    rows = ["| class | " + " | ".join(splits) + " |", "|---|" + "---:|" * len(splits)]
    totals = {s: sum(manifest["splits"][s]["class_counts"].values()) for s in splits}
    for name in manifest["classes"]:
        cells = [f"{100 * manifest['splits'][s]['class_counts'][name] / totals[s]:.2f}"
                 for s in splits]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    ign = [f"{100 * manifest['splits'][s]['ignore_count'] / (totals[s] or 1):.2f}" for s in splits]
    rows.append("| (ignore / no return, % of labelled) | " + " | ".join(ign) + " |")
    rows.append("| scans | " + " | ".join(str(len(manifest["splits"][s]["files"]))
                                       for s in splits) + " |")
    return "\n".join(rows)


def speed(domain: str, kind: str, n: int) -> float:
    """Seconds to generate and write ``n`` train items."""
    cfg = DatasetConfig(domain=domain, kind=kind, n_train=n, n_val=0, n_test=0, n_shifted=0,
                        seed=123)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        generate_dataset(cfg, tmp)
        return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--indoor", type=Path, required=True, help="indoor dataset directory")
    p.add_argument("--outdoor", type=Path, required=True, help="outdoor dataset directory")
    p.add_argument("--figures", type=Path, default=Path("docs/figures"))
    p.add_argument("--speed", action="store_true", help="also time 100 scans and 20 pairs")
    args = p.parse_args()
    args.figures.mkdir(parents=True, exist_ok=True)
    for domain, root in (("indoor", args.indoor), ("outdoor", args.outdoor)):
        render(root, "train", args.figures / f"sim_{domain}.png",
               f"{domain}: train scans, top-down, coloured by label (star: sensor)")
        render(root, "test_shifted", args.figures / f"sim_{domain}_shifted.png",
               f"{domain}: shifted test scans (unseen shapes, other sensor)")
        for split, tag in (("train", ""), ("test_shifted", "_shifted")):
            colour_views(root, split, args.figures / f"sim_{domain}_colour{tag}.png",
                         f"{domain} {split}: the RGB-D camera's colour image and the labels")
        print(f"\n### {domain} class frequencies (% of labelled points)\n")
        print(frequency_table(root))
    if args.speed:
        for domain in ("indoor", "outdoor"):
            t = speed(domain, "scans", 100)
            print(f"{domain}: 100 scans in {t:.1f} s ({100 / t:.1f} scans/s)")
            t = speed(domain, "pairs", 20)
            print(f"{domain}: 20 pairs in {t:.1f} s")


if __name__ == "__main__":
    main()
