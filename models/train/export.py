"""`reloc export`: trained checkpoint -> a model directory the runtime loads.

A model directory holds image_encoder.onnx, mesh_encoder.onnx (both carrying the model's
metadata as JSON under the `reloc` key of their metadata_props) and heads.npz (the single-layer
matching heads, run in numpy by the routing).
"""
from __future__ import annotations

import argparse
import json
import os
import warnings

import numpy as np
import onnx
import torch

from methods.paper.features import NUM_FEATURES
from methods.paper.preprocess import DEFAULT_NORMALISATION, Normalisation
from models.train.networks import GatsLoc, NetConfig

FORMAT_VERSION = 1


def model_metadata(model: GatsLoc, name: str, version: str, norm: Normalisation,
                   extra: dict | None = None) -> dict:
    cfg = model.cfg
    return {
        "format_version": FORMAT_VERSION, "name": name, "version": version,
        "input_height": cfg.height, "input_width": cfg.width_px, "input_channels": 4,
        "level_shapes": [list(s) for s in cfg.level_shapes], "level_dims": list(cfg.level_dims),
        "descriptor_dim": int(sum(cfg.level_dims)), "num_features": NUM_FEATURES,
        "neighbours": cfg.neighbours, "width": cfg.width, "mesh_width": cfg.mesh_width,
        "normalisation": norm.to_dict(), "net_config": cfg.to_dict(), **(extra or {}),
    }


class InImageHead(torch.nn.Module):
    """The level-0 classifier over a whole mesh's float16 level-0 embeddings, as one ONNX
    graph (onnxruntime fuses and threads what numpy does in several passes)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("w", weight.detach().clone().reshape(-1, 1))
        self.register_buffer("b", bias.detach().clone().reshape(1))

    def forward(self, e0: torch.Tensor, f0: torch.Tensor) -> torch.Tensor:
        diff = torch.abs(e0.float() - f0)
        return torch.sigmoid(torch.matmul(diff, self.w) + self.b).squeeze(1)


def _stamp(path: str, meta: dict) -> None:
    m = onnx.load(path)
    del m.metadata_props[:]
    entry = m.metadata_props.add()
    entry.key, entry.value = "reloc", json.dumps(meta)
    m.producer_name = "reloc"
    onnx.save(m, path)


def export_model(model: GatsLoc, out_dir: str, name: str, version: str = "1",
                 norm: Normalisation = DEFAULT_NORMALISATION, extra_meta: dict | None = None) -> str:
    """Write the three files of `model` into out_dir (created). Returns out_dir."""
    os.makedirs(out_dir, exist_ok=True)
    model.eval()
    cfg = model.cfg
    meta = model_metadata(model, name, version, norm, extra_meta)
    img_path = os.path.join(out_dir, "image_encoder.onnx")
    mesh_path = os.path.join(out_dir, "mesh_encoder.onnx")
    rgbd = torch.zeros(1, 4, cfg.height, cfg.width_px)
    n = 64
    feats = torch.zeros(n, NUM_FEATURES)
    nbr = torch.randint(-1, n, (n, cfg.neighbours), generator=torch.Generator().manual_seed(0))
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(model.image, (rgbd,), img_path, dynamo=False, opset_version=17,
                          input_names=["rgbd"], output_names=[f"level{i}" for i in range(len(cfg.level_dims))],
                          dynamic_axes={"rgbd": {0: "batch"},
                                        **{f"level{i}": {0: "batch"} for i in range(len(cfg.level_dims))}})
        torch.onnx.export(model.mesh, (feats, nbr), mesh_path, dynamo=False, opset_version=17,
                          input_names=["features", "neighbours"], output_names=["embeddings"],
                          dynamic_axes={"features": {0: "vertices"}, "neighbours": {0: "vertices"},
                                        "embeddings": {0: "vertices"}})
        head = InImageHead(model.heads.conf[0].weight, model.heads.conf[0].bias)
        d0 = cfg.level_dims[0]
        torch.onnx.export(head, (torch.zeros(n, d0, dtype=torch.float16), torch.zeros(1, d0)),
                          os.path.join(out_dir, "in_image.onnx"), dynamo=False, opset_version=17,
                          input_names=["e0", "f0"], output_names=["p0"],
                          dynamic_axes={"e0": {0: "vertices"}, "p0": {0: "vertices"}})
    _stamp(img_path, meta)
    _stamp(mesh_path, meta)
    np.savez(os.path.join(out_dir, "heads.npz"), **model.heads.to_numpy())
    return out_dir


def export_random_model(out_dir: str, seed: int = 0) -> str:
    """The real networks at their tiny width, randomly initialised, exported to out_dir.

    For tests, so they do not depend on shipped weights. Returns out_dir.
    """
    torch.manual_seed(seed)
    model = GatsLoc(NetConfig.tiny())
    return export_model(model, out_dir, name=os.path.basename(os.path.normpath(out_dir)) or "random",
                        version=f"random-{seed}", extra_meta={"trained": False})


def load_checkpoint(path: str) -> tuple[GatsLoc, dict]:
    state = torch.load(path, map_location="cpu", weights_only=False)
    return GatsLoc.from_state_dict(state["model"]), state


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="checkpoint written by `reloc train` (.pt)")
    parser.add_argument("--out", required=True, help="model directory to write, e.g. models/gatsloc-cpu")
    parser.add_argument("--name", default=None, help="model name (default: the directory name)")
    parser.add_argument("--version", default=None)


def run(args: argparse.Namespace) -> int:
    model, state = load_checkpoint(args.checkpoint)
    name = args.name or os.path.basename(os.path.normpath(args.out))
    version = args.version or f"step{state.get('step', 0)}"
    extra = {"trained": True, "train_step": int(state.get("step", 0)), "stage": state.get("stage")}
    export_model(model, args.out, name, version, extra_meta=extra)
    print(f"exported {name} ({version}) to {args.out}")
    return 0
