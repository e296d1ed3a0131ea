"""CI-sized training: the tiny networks on a tiny generated scene for a few steps."""
from __future__ import annotations

import csv
import os

import numpy as np
import pytest
from tiny_scene import TinyDataset

from models.train.data import load_scene
from models.train.networks import NetConfig
from models.train.train import TrainConfig, Trainer


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    ds = TinyDataset(frames_per_sequence=4)
    cache = str(tmp_path_factory.mktemp("cache"))
    return (load_scene(ds, "tiny", ds.sequences("train"), 1, cache),
            load_scene(ds, "tiny", ds.sequences("val"), 1, cache))


def _run(out, scenes, val, steps1, steps2=0, time_limit=None):
    cfg = TrainConfig(out=out, steps1=steps1, steps2=steps2, batch_frames=2, patches=6, patch_hops=1,
                      warmup=3, lr=3e-3, image_aug=False, time_limit_s=time_limit, net=NetConfig.tiny().to_dict())
    return Trainer(cfg, scenes, val).run()


def _losses(out):
    return [float(r["total"]) for r in csv.DictReader(open(os.path.join(out, "loss_log.csv")))]


def test_loss_falls(tiny_scene, tmp_path):
    train, val = tiny_scene
    out = str(tmp_path / "run")
    _run(out, [train], [val], steps1=30)
    losses = _losses(out)
    assert len(losses) == 30
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])
    assert os.path.isfile(os.path.join(out, "loss_curve.png"))
    assert os.path.isfile(os.path.join(out, "val_metrics.json"))


def test_resume_continues_from_checkpoint(tiny_scene, tmp_path):
    train, _ = tiny_scene
    out = str(tmp_path / "run")
    _run(out, [train], None, steps1=4, steps2=2, time_limit=0.0)   # stops after one step
    assert len(_losses(out)) == 1
    _run(out, [train], None, steps1=4, steps2=2)
    rows = list(csv.DictReader(open(os.path.join(out, "loss_log.csv"))))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    assert [int(r["stage"]) for r in rows] == [1, 1, 1, 1, 2, 2]


def test_stage3_refines_from_a_checkpoint(tiny_scene, tmp_path):
    train, val = tiny_scene
    first = _run(str(tmp_path / "generic"), [train], None, steps1=3)
    cfg = TrainConfig(out=str(tmp_path / "refined"), stage=3, steps3=3, batch_frames=2, patches=6, patch_hops=1,
                      warmup=1, image_aug=False)
    Trainer(cfg, [val], None, init=first).run()
    rows = list(csv.DictReader(open(tmp_path / "refined" / "loss_log.csv")))
    assert [int(r["stage"]) for r in rows] == [3, 3, 3]
    # the refined model keeps the generic model's (tiny) architecture, from the checkpoint
    import torch
    state = torch.load(tmp_path / "refined" / "checkpoint.pt", weights_only=False)
    assert state["model"]["cfg"]["width"] == NetConfig.tiny().width
