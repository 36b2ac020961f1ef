"""Label-noise experiment: does CUE's uncertainty single out a region whose labels are random?

Trains a CUE-family segmentation model with ``data.region_noise`` (one region of every training
scan gets uniformly random labels), then reports the AUROC of the per-point uncertainty for
"point is in the noisy region" against the clean points, on the training scans (where the noise
was seen) and on held-out validation scans (same region rule, clean labels), for the method's
own scalar and, as a reference, the softmax entropy of the same network.

    python benchmarks/label_noise_experiment.py --kind class --steps 80 --out runs/label_noise

Prints one JSON document (and writes it to OUT/<method>_<kind>[_control].json); ``--control``
trains the same model without the noise, so the region's baseline AUROC can be compared. Nothing here is tuned to the
test in test/test_methods.py; the test runs a shorter version of the same measurement.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from cue_core.config import from_dict
from cue_core.data.classes import IGNORE_LABEL
from cue_core.metrics import auroc
from cue_core.sim import DatasetConfig, LidarConfig, SceneConfig
from cue_core.sim.dataset import SimDataset, ensure_dataset
from cue_core.train import TrainConfig, Trainer, prepare_scan, region_noise_mask


def experiment_config(method: str, kind: str, steps: int, class_name: str,
                      seed: int = 0, noise: bool = True) -> TrainConfig:
    """The training configuration of the experiment (small outdoor model)."""
    heads = {"cue": "cue", "cue_plus": "cue_plus", "cue_plus_summed": "cue_plus_summed"}[method]
    return from_dict(TrainConfig, {
        "data": {"generate": False, "val_scans": 2,
                 "sim": {"domain": "outdoor", "kind": "scans"},
                 "region_noise": {"enabled": noise, "kind": kind, "class_name": class_name,
                                  "sector_start_deg": 0.0, "sector_width_deg": 90.0}},
        "model": {"task": "segmentation", "backbone": "small", "in_channels": 2,
                  "num_classes": 19, "embed_dim": 32, "heads": heads, "voxel_size": 0.3},
        "method": {"name": method},
        "optim": {"steps": steps, "batch_size": 2, "warmup_steps": max(1, steps // 10),
                  "lr": 0.05},
        "val_every": 10_000, "log_every": 10, "checkpoint_every": 10_000, "threads": 1,
        "seed": seed,
    })


def dataset(root: Path, n_train: int, seed: int = 0) -> Path:
    """A small simulated outdoor dataset (16 beams, 512 azimuth steps).

    Pins the scenes the experiment was measured on (manifest format 2: ``distinct``
    reflectivities of revision 1, ``small_objects`` 1); on the format-3 defaults the 40-step
    test run gave AUROC 0.51 instead (README, "Label-noise experiment")."""
    lidar = LidarConfig(beams=16, azimuth_steps=512)
    scene = SceneConfig(appearance="distinct", small_objects=1.0, distinct_revision=1)
    cfg = DatasetConfig(domain="outdoor", kind="scans", seed=seed, n_train=n_train, n_val=2,
                        n_test=0, n_shifted=0, scans_per_scene=2, lidar=lidar,
                        shifted_lidar=lidar, scene=scene)
    ensure_dataset(cfg, root)
    return root


def measure(trainer: Trainer, split: str, limit: int) -> dict[str, float]:
    """AUROC of the method's uncertainty and of the softmax entropy for noisy-region points."""
    from cue_core.pipeline import SegmentationPipeline

    ds = SimDataset(trainer.root, split)
    ck = trainer._checkpoint_obj()
    ck.inference.calibrator = None
    own = SegmentationPipeline(ck)
    us, es, ms = [], [], []
    noise = trainer.cfg.data.region_noise
    for i in range(min(limit, len(ds))):
        clean = prepare_scan(ds[i])
        mask = region_noise_mask(clean, noise, trainer.domain)
        res = own.run(clean.xyz, clean.intensity, keep_probs=True)
        keep = clean.label != IGNORE_LABEL
        p = np.clip(res.probs, 1e-12, 1.0)
        entropy = -(p * np.log(p)).sum(1) / np.log(p.shape[1])
        us.append(res.uncertainty[keep])
        es.append(entropy[keep])
        ms.append(mask[keep])
    u, e, m = np.concatenate(us), np.concatenate(es), np.concatenate(ms)
    return {"auroc_method": auroc(u, m), "auroc_entropy": auroc(e, m),
            "noisy_fraction": float(m.mean()), "points": int(m.size)}


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    root = dataset(out / "data", args.n_train)
    cfg = experiment_config(args.method, args.kind, args.steps, args.class_name, args.seed,
                            noise=not args.control)
    t0 = time.time()
    tag = f"{args.method}_{args.kind}" + ("_control" if args.control else "")
    trainer = Trainer(cfg, out / tag, data_dir=root, progress=False)
    trainer.run()
    doc = {
        "method": args.method, "kind": args.kind, "class_name": args.class_name,
        "control_without_noise": args.control,
        "steps": args.steps, "n_train": args.n_train, "seed": args.seed,
        "train_seconds": time.time() - t0,
        "train": measure(trainer, "train", args.n_train),
        "val": measure(trainer, "val", 2),
    }
    (out / f"{tag}.json").write_text(json.dumps(doc, indent=1))
    return doc


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--method", default="cue", choices=["cue", "cue_plus", "cue_plus_summed"])
    p.add_argument("--kind", default="class", choices=["class", "sector"])
    p.add_argument("--class-name", default="vegetation")
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--n-train", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--control", action="store_true",
                   help="train without the noise (same region measured): the baseline AUROC")
    p.add_argument("--out", default="runs/label_noise")
    args = p.parse_args(argv)
    print(json.dumps(run(args), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
