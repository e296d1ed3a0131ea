"""The generic grid encoder (PyTorch): a Darknet-style backbone with GroupNorm and a small
feature pyramid, two grids of L2-normalised cell embeddings (1/8 and 1/16 of the input).

Trained alone (`models/train/grid_train.py`) with a dense InfoNCE between a camera frame and a
render of the room's mesh from a nearby pose; exported to ONNX for `methods.gatsloc`.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from methods.gatsloc.encoder import CHANNELS, FINE_STRIDE, GRID_WIDTH, PAD_TO


@dataclass
class GridConfig:
    """Channel counts of the backbone stages (1/2 ... 1/32), the pyramid's widths and the
    embedding dimension."""

    stages: tuple[int, ...] = (16, 32, 64, 128, 192)
    blocks: tuple[int, ...] = (0, 1, 2, 2, 1)
    coarse_width: int = 128
    fine_width: int = 96
    dim: int = 64

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GridConfig:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    @classmethod
    def tiny(cls) -> GridConfig:
        return cls(stages=(8, 8, 16, 16, 16), blocks=(0, 0, 1, 1, 0), coarse_width=16, fine_width=16, dim=16)


def _groups(c: int) -> int:
    return max(1, min(8, c // 4))


class ConvGN(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1) -> None:
        super().__init__(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.GroupNorm(_groups(cout), cout),
                         nn.LeakyReLU(0.1, inplace=True))


class Residual(nn.Module):
    """Darknet's block: 1x1 halving, 3x3 restoring, added to the input."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.body = nn.Sequential(ConvGN(c, c // 2, 1), ConvGN(c // 2, c, 3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class GridNet(nn.Module):
    def __init__(self, cfg: GridConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or GridConfig()
        stages, cin = [], CHANNELS
        for c, n in zip(cfg.stages, cfg.blocks, strict=True):
            stages.append(nn.Sequential(ConvGN(cin, c, 3, 2), *[Residual(c) for _ in range(n)]))
            cin = c
        self.stages = nn.ModuleList(stages)
        s8, s16, s32 = cfg.stages[2], cfg.stages[3], cfg.stages[4]
        self.lat32 = nn.Conv2d(s32, cfg.coarse_width, 1)
        self.lat16 = nn.Conv2d(s16, cfg.coarse_width, 1)
        self.smooth16 = ConvGN(cfg.coarse_width, cfg.coarse_width, 3)
        self.head16 = nn.Conv2d(cfg.coarse_width, cfg.dim, 1)
        self.down16 = nn.Conv2d(cfg.coarse_width, cfg.fine_width, 1)
        self.lat8 = nn.Conv2d(s8, cfg.fine_width, 1)
        self.smooth8 = ConvGN(cfg.fine_width, cfg.fine_width, 3)
        self.head8 = nn.Conv2d(cfg.fine_width, cfg.dim, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        f8, f16, f32 = feats[2], feats[3], feats[4]
        p16 = self.lat16(f16) + F.interpolate(self.lat32(f32), scale_factor=2.0, mode="nearest")
        p16 = self.smooth16(p16)
        p8 = self.lat8(f8) + F.interpolate(self.down16(p16), scale_factor=2.0, mode="nearest")
        p8 = self.smooth8(p8)
        fine = F.normalize(self.head8(p8), dim=1)
        coarse = F.normalize(self.head16(p16), dim=1)
        return fine, coarse


def export_onnx(net: GridNet, path: str, meta: dict) -> None:
    """Write the encoder with dynamic height and width; `meta` goes under the 'reloc' key."""
    import onnx

    net = net.eval()
    x = torch.zeros(1, CHANNELS, 8 * PAD_TO // FINE_STRIDE * 8, GRID_WIDTH)
    with torch.no_grad():
        torch.onnx.export(net, (x,), path, input_names=["x"], output_names=["fine", "coarse"],
                          dynamic_axes={"x": {2: "h", 3: "w"}, "fine": {2: "hf", 3: "wf"},
                                        "coarse": {2: "hc", 3: "wc"}},
                          opset_version=17, dynamo=False)
    model = onnx.load(path)
    entry = model.metadata_props.add()
    entry.key, entry.value = "reloc", json.dumps({**meta, "dim": net.cfg.dim, "config": net.cfg.to_dict()})
    onnx.save(model, path)
