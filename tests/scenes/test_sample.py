"""The committed sample scene: contract files, size, and frames that show a changed room."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import open3d as o3d

from core.geometry import backproject_depth, transform_points
from scenes import open_dataset
from scenes.samplescene import SampleDataset

SAMPLE = Path(__file__).resolve().parents[2] / "scenes" / "sample"


def test_sample_files_and_size() -> None:
    total = sum(f.stat().st_size for f in SAMPLE.rglob("*") if f.is_file())
    assert total <= 5_000_000, f"sample is {total / 1e6:.2f} MB"
    info = json.loads((SAMPLE / "scene.json").read_text())
    assert set(info) >= {"up", "dynamic_classes", "intrinsics", "depth_scale"}
    assert set(info["intrinsics"]) >= {"fx", "fy", "cx", "cy", "width", "height"} and info["depth_scale"] == 1000
    frames = sorted(os.listdir(SAMPLE / "frames"))
    assert sum(f.endswith(".depth.png") for f in frames) >= 10
    assert sum(f.endswith(".pose.txt") for f in frames) == sum(f.endswith(".depth.png") for f in frames)


def test_sample_reader_and_change_against_reference() -> None:
    ds = open_dataset(str(SAMPLE))
    assert isinstance(ds, SampleDataset)
    mesh = ds.reference_mesh("sample")
    assert 30_000 <= len(mesh.vertices) <= 45_000
    assert mesh.movable.any() and not mesh.movable.all()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    on_ref, off_ref = [], []
    for frame in ds.frames(ds.sequences()[0]):
        pts, _ = backproject_depth(frame.depth, frame.intrinsics)
        world = transform_points(frame.world_from_camera, pts.astype(np.float64)).astype(np.float32)
        dist = scene.compute_distance(o3d.core.Tensor(world)).numpy()
        on_ref.append((dist < 0.05).mean())
        off_ref.append((dist > 0.10).mean())
    assert np.median(on_ref) > 0.7  # mostly the same room ...
    assert max(off_ref) > 0.01      # ... but some frames see what moved
