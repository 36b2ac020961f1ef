"""The shipped models: every index entry loads, and a shipped file reproduces its model card.

``python -m cue_core.ship`` scores the fp16 file on its dataset's validation split and writes
the numbers (and the dataset's full configuration) into ``<name>.json`` beside the card. Here the
split is regenerated from that configuration by the simulator and the shipped file scored again.
"""

from __future__ import annotations

import json

import pytest

from cue_core.checkpoint import load_checkpoint
from cue_core.config import from_dict
from cue_core.evaluate import evaluate_segmentation
from cue_core.pipeline import SegmentationPipeline
from cue_core.resources import weights_path
from cue_core.shipped import load_index
from cue_core.sim import DatasetConfig
from cue_core.sim.dataset import generate_split

# the cheapest shipped segmentation model to re-check (indoor val scans generate fastest)
CHECKED = ("indoor_se", "outdoor_se")


def _check_file():
    for name in CHECKED:
        try:
            return name, json.loads(weights_path(f"{name}.json").read_text())
        except Exception:  # noqa: BLE001 - not shipped with a check file
            continue
    pytest.fail(f"none of {CHECKED} is shipped with its <name>.json check metrics")


def test_every_index_entry_loads_with_its_card():
    for domain, methods in load_index().items():
        for method, file in methods.items():
            ck = load_checkpoint(weights_path(file))
            assert ck.domain == domain
            if method.startswith("features_"):  # geometric features (registration node)
                assert ck.model.task == "features"
                method = method.removeprefix("features_")
            assert ck.method == ("se" if method == "temp_scaling" else method)
            card = weights_path(file.replace(".pt", ".md")).read_text()
            assert f"method: `{ck.method}`" in card


def test_shipped_model_reproduces_its_card_metrics():
    name, check = _check_file()
    card = weights_path(f"{name}.md").read_text()
    for key in ("accuracy", "miou"):
        assert f"{key} {check['metrics'][key]:.4f}" in card  # the card states these numbers
    cfg = from_dict(DatasetConfig, check["dataset"])
    scans = list(generate_split(cfg, check["split"]))
    assert len(scans) == check["n_items"] >= 60  # the minimum validation size
    pipe = SegmentationPipeline(load_checkpoint(weights_path(f"{name}.pt")))
    got = evaluate_segmentation(pipe, scans, n_boot=0).metrics
    assert got["accuracy"] == pytest.approx(check["metrics"]["accuracy"], abs=0.005)
    assert got["miou"] == pytest.approx(check["metrics"]["miou"], abs=0.005)
    assert got["auroc"] == pytest.approx(check["metrics"]["auroc"], abs=0.01)


def test_ship_writes_weights_card_and_a_reproducible_check(tmp_path):
    from cue_core.ship import main as ship_main
    from cue_core.train import Trainer
    from train_helpers import tiny_config, tiny_scans

    root = tiny_scans(tmp_path / "data", domain="indoor", n_val=2)
    Trainer(tiny_config("se", domain="indoor"), tmp_path / "run", data_dir=root,
            progress=False).run()
    out = tmp_path / "weights"
    out.mkdir()
    assert ship_main([str(tmp_path / "run"), "--name", "tiny_se", "--out", str(out)]) == 0
    check = json.loads((out / "tiny_se.json").read_text())
    assert check["n_items"] == 2 and check["split"] == "val" and check["method"] == "se"
    lo, hi = check["uncertainty_p05_p95"]
    assert 0.0 <= lo <= hi <= 1.0  # normalised entropy
    card = (out / "tiny_se.md").read_text()
    assert f"accuracy {check['metrics']['accuracy']:.4f}" in card
    # the split regenerated from the stored configuration gives the same numbers
    scans = list(generate_split(from_dict(DatasetConfig, check["dataset"]), "val"))
    pipe = SegmentationPipeline(load_checkpoint(out / "tiny_se.pt"))
    got = evaluate_segmentation(pipe, scans, n_boot=0).metrics
    assert got["accuracy"] == pytest.approx(check["metrics"]["accuracy"], abs=1e-6)
    assert got["miou"] == pytest.approx(check["metrics"]["miou"], abs=1e-6)


def test_partial_checkpoint_shares_the_frozen_network_of_its_base(tmp_path):
    import shutil

    import numpy as np

    from cue_core.errors import CheckpointError
    from cue_core.ship import ship
    from cue_core.sim.dataset import SimDataset
    from cue_core.train import Trainer
    from train_helpers import tiny_config, tiny_scans

    root = tiny_scans(tmp_path / "data", n_val=1)
    Trainer(tiny_config("se"), tmp_path / "se", data_dir=root, progress=False).run()
    cue = tiny_config("cue", optim={"steps": 0, "head_steps": 2},
                      method={"two_stage": True}, init_checkpoint=str(tmp_path / "se/model.pt"))
    Trainer(cue, tmp_path / "cue", data_dir=root, progress=False).run()
    out = tmp_path / "w"
    out.mkdir()
    ship(tmp_path / "se", "m_se", out)
    ship(tmp_path / "cue", "m_cue_full", out)
    ship(tmp_path / "cue", "m_cue", out, base="m_se")
    assert (out / "m_cue.pt").stat().st_size < 0.2 * (out / "m_cue_full.pt").stat().st_size
    assert "Partial file" in (out / "m_cue.md").read_text()
    scan = SimDataset(root, "val")[0]
    full = SegmentationPipeline(load_checkpoint(out / "m_cue_full.pt")).run(scan.xyz,
                                                                           scan.intensity)
    part = SegmentationPipeline(load_checkpoint(out / "m_cue.pt")).run(scan.xyz, scan.intensity)
    np.testing.assert_array_equal(full.label, part.label)
    np.testing.assert_array_equal(full.uncertainty, part.uncertainty)
    # alone, or beside another base, it refuses to load and says why
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(out / "m_cue.pt", lone)
    with pytest.raises(CheckpointError, match="must lie beside it"):
        load_checkpoint(lone / "m_cue.pt")
    shutil.copy(out / "m_cue_full.pt", lone / "m_se.pt")
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_checkpoint(lone / "m_cue.pt")
