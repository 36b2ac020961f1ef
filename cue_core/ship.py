"""Ship a trained model: fp16 weights under ``cue_core/weights`` plus its model card.

    python -m cue_core.ship runs/ship/outdoor_segmentation_cue_plus --name outdoor_cue_plus

reads ``RUN/model.pt`` (written by :mod:`cue_core.train`), writes
``cue_core/weights/<name>.pt`` (fp16 weights, same metadata) and ``cue_core/weights/<name>.md``
(the model card: what it is, the exact training command, config, data seed, validation metrics,
training time, package version and git hash). The card is rendered from the checkpoint's own
metadata, so it cannot drift from the file. With the training dataset at hand (``--data``, by
default the directory the checkpoint was trained on) the *shipped fp16 file* is also scored on
its validation split; those numbers go into the card and into ``<name>.json`` together with the
dataset's full configuration, so a test can regenerate the split and check the file.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cue_core.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from cue_core.errors import CueError

__all__ = ["ship", "model_card", "check_metrics", "main"]

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


def _plain(value: Any) -> Any:
    """Metadata values the trainer stored as repr strings, parsed back when possible."""
    if isinstance(value, str) and value[:1] in "{[":
        try:
            return ast.literal_eval(value)
        except (ValueError, SyntaxError):
            return value
    return value


def _refit_note(meta: dict[str, Any]) -> str:
    """Card text for a map refitted after training (``cue_core.train --recalibrate``)."""
    refit = meta.get("recalibrated")
    if not isinstance(refit, dict):
        return ""
    return (f"; refitted on {refit.get('time', '?')} (git `{refit.get('git_hash', '?')}`) "
            "with `python -m cue_core.train --recalibrate`, weights unchanged")


def model_card(ckpt: Checkpoint, name: str) -> str:
    """Markdown model card of a checkpoint (from its metadata only)."""
    meta = {k: _plain(v) for k, v in ckpt.meta.items()}
    val = meta.get("val") if isinstance(meta.get("val"), dict) else {}
    lines = [
        f"# Model card: `{name}`",
        "",
        f"- method: `{ckpt.method}`; domain: `{ckpt.domain}`; task: `{ckpt.model.task}`",
        f"- backbone: `{ckpt.model.backbone}`, embedding D = {ckpt.model.embed_dim}, heads "
        f"`{ckpt.model.heads}`, voxel {ckpt.model.voxel_size} m, inputs: occupancy + "
        f"{', '.join(ckpt.input_fields) or 'nothing else'}",
        f"- classes ({len(ckpt.class_names)}): {', '.join(ckpt.class_names)}",
        f"- trained for {meta.get('step', '?')} steps in "
        f"{float(meta.get('train_seconds', float('nan'))) / 60:.1f} min on the 2-core CPU "
        "of the development machine (shared with other jobs), world size "
        f"{meta.get('world_size', 1)}",
        f"- data: simulated (`cue_core.sim`), seed {meta.get('data_seed', '?')}",
        f"- calibration: isotonic map fitted on the validation split "
        f"({(meta.get('calibration') or {}).get('calibration_points', '?')} points); "
        f"temperature {ckpt.inference.temperature:.4f}" + _refit_note(meta),
        f"- package {meta.get('package_version', '?')}, git `{meta.get('git_hash', '?')}`",
        "",
        "## Command",
        "",
        "```bash",
        "python -m cue_core.train " + " ".join(str(meta.get("command", "")).split()[1:]),
        f"python -m cue_core.ship <out dir> --name {name}",
        "```",
        "",
        "## Validation metrics (the trainer's final validation pass)",
        "",
    ]
    if val:
        lines += [f"- accuracy: {val.get('accuracy', float('nan')):.4f}",
                  f"- mIoU: {val.get('miou', float('nan')):.4f}", "",
                  "| class | IoU |", "|---|---|"]
        for cls, iou in (val.get("iou") or {}).items():
            lines.append(f"| {cls} | {'n/a' if iou is None else f'{iou:.3f}'} |")
    else:
        lines.append("(none stored)")
    config = meta.get("config")
    lines += ["", "## Training config", "", "```json",
              json.dumps(config, indent=1, default=str) if config else "(none stored)", "```",
              ""]
    return "\n".join(lines)


CHECK_METRICS = ("accuracy", "miou", "paper_ece", "auroc", "aurc", "fmr", "hit_ratio")


def check_metrics(weights: str | Path, data: str | Path, split: str = "val") -> dict[str, Any]:
    """Score a (shipped) checkpoint on ``split`` of dataset ``data`` (no bootstrap).

    Returns:
        ``{"split", "n_items", "dataset": DatasetConfig as a dict, "metrics": {...}}``.
    """
    from cue_core.config import to_dict
    from cue_core.evaluate import FEATURE_TAU1, evaluate_features, evaluate_segmentation
    from cue_core.pipeline import SegmentationPipeline
    from cue_core.sim.dataset import SimDataset

    ck = load_checkpoint(weights)
    ds = SimDataset(data, split)
    items = [ds[i] for i in range(len(ds))]
    if ck.model.task == "segmentation":
        ev: Any = evaluate_segmentation(SegmentationPipeline(ck), items, n_boot=0)
    else:
        ev = evaluate_features(ck, items, ck.method, n_boot=0,
                               tau1=FEATURE_TAU1.get(ck.domain, 0.1))
    keep = {k: float(ev.metrics[k]) for k in CHECK_METRICS if k in ev.metrics}
    # the raw uncertainty's 5-95 % range: a colour ramp that is not flat for this model
    lo, hi = np.percentile(np.asarray(ev.uncertainty, np.float64), [5.0, 95.0])
    return {"split": split, "n_items": len(items), "dataset": to_dict(ds.config),
            "metrics": keep, "uncertainty_p05_p95": [float(lo), float(hi)]}


def _check_section(check: dict[str, Any]) -> str:
    rows = ", ".join(f"{k} {v:.4f}" for k, v in check["metrics"].items())
    return ("\n## Metrics of this file (fp16) on the validation split\n\n"
            f"{check['n_items']} {check['split']} items of the simulated dataset (seed "
            f"{check['dataset'].get('seed')}, configuration in the `.json` beside this card): "
            f"{rows}. `test/test_shipped_models.py` regenerates the split and checks them. "
            "5-95 % range of the raw uncertainty (a colour ramp for "
            f"`uncertainty_colormap_range`): {check['uncertainty_p05_p95'][0]:.4g} .. "
            f"{check['uncertainty_p05_p95'][1]:.4g}.\n")


def ship(run_dir: str | Path, name: str, out_dir: str | Path = WEIGHTS_DIR,
         data: str | Path | None = None, note: str = "", base: str = "") -> tuple[Path, Path]:
    """Write ``<out_dir>/<name>.pt`` (fp16), ``<name>.md`` and, with a dataset, ``<name>.json``.

    Args:
        run_dir: training output directory holding ``model.pt``.
        name: file stem (the names ``cue_core/weights/index.json`` expects).
        out_dir: weights directory.
        data: dataset directory for the check metrics; None = the training's, if it exists.
        note: a provenance paragraph for the card (e.g. the sweep command that made the run).
        base: stem of a shipped file in ``out_dir`` whose identical tensors this one omits
            (a two-stage model and its frozen ``se`` network).
    """
    ckpt = load_checkpoint(Path(run_dir) / "model.pt")
    out_dir = Path(out_dir)
    weights = save_checkpoint(
        out_dir / f"{name}.pt", ckpt.net, method=ckpt.method, domain=ckpt.domain,
        class_names=ckpt.class_names, class_colors=ckpt.class_colors,
        input_fields=ckpt.input_fields, inference=ckpt.inference, meta=ckpt.meta, half=True,
        base=out_dir / f"{base}.pt" if base else None)
    card = out_dir / f"{name}.md"
    text = model_card(ckpt, name)
    if base:
        text += (f"\n**Partial file**: holds only the tensors that differ from `{base}.pt` (the "
                 "frozen network it shares); it loads only with that file beside it.\n")
    if note:
        text += f"\n## Provenance\n\n{note}\n"
    data = data if data is not None else ckpt.meta.get("data")
    if data and (Path(data) / "manifest.json").is_file():
        check = {"name": name, "method": ckpt.method, "domain": ckpt.domain,
                 **check_metrics(weights, data)}
        (out_dir / f"{name}.json").write_text(json.dumps(check, indent=1) + "\n")
        text += _check_section(check)
    card.write_text(text)
    return weights, card


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(
        prog="python -m cue_core.ship", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", help="training output directory holding model.pt")
    parser.add_argument("--name", required=True,
                        help="file stem under the weights directory, e.g. outdoor_cue_plus "
                             "(the names cue_core/weights/index.json expects)")
    parser.add_argument("--out", default=str(WEIGHTS_DIR),
                        help="weights directory (default: the package's cue_core/weights)")
    parser.add_argument("--data", default=None,
                        help="dataset whose val split scores the shipped file (default: the "
                             "one the checkpoint was trained on, when it still exists)")
    parser.add_argument("--note", default="",
                        help="provenance paragraph added to the card (how the run was made)")
    parser.add_argument("--base", default="",
                        help="stem of a shipped file in --out whose identical tensors this one "
                             "omits (e.g. indoor_se for a two-stage indoor_cue)")
    args = parser.parse_args(argv)
    try:
        weights, card = ship(args.run_dir, args.name, args.out, args.data, args.note, args.base)
    except CueError as err:
        print(f"ship: {err}", file=sys.stderr)
        return 1
    print(f"wrote {weights} ({weights.stat().st_size / 1e6:.1f} MB) and {card}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
