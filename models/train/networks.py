"""The GATs-Loc networks in PyTorch: the Darknet-style image encoder with one prediction block
per grid level, the GATNorm mesh encoder, and the matching heads.

Shapes follow core/geometry.py (LEVEL_SHAPES, LEVEL_DIMS); the runtime reads them back
from the exported files, never from here.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from core.geometry import LEVEL_DIMS, LEVEL_SHAPES, NET_HEIGHT, NET_WIDTH
from methods.paper.features import NUM_FEATURES


@dataclass
class NetConfig:
    """Sizes of both encoders. `width` multiplies every channel count of the image encoder
    (1.0 = the paper's 32 stem filters); `mesh_width` does the same for the GAT blocks."""

    width: float = 0.25
    channel_cap: int = 512
    set_blocks: tuple[int, ...] = (1, 1, 2, 2, 2, 1, 1, 1)
    mesh_width: float = 0.5
    gat_dims: tuple[int, ...] = (32, 32, 64, 64, 64, 128, 128)
    gat_heads: tuple[int, ...] = (2, 2, 4, 4, 4, 4, 4)
    neighbours: int = 8
    height: int = NET_HEIGHT
    width_px: int = NET_WIDTH
    level_shapes: tuple[tuple[int, int], ...] = LEVEL_SHAPES
    level_dims: tuple[int, ...] = LEVEL_DIMS

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NetConfig:
        d = dict(d)
        for k in ("set_blocks", "gat_dims", "gat_heads", "level_dims"):
            if k in d:
                d[k] = tuple(d[k])
        if "level_shapes" in d:
            d["level_shapes"] = tuple(tuple(s) for s in d["level_shapes"])
        return cls(**d)

    @classmethod
    def tiny(cls) -> NetConfig:
        """The smallest real configuration, for tests and the random fixture model."""
        return cls(width=0.125, channel_cap=256, set_blocks=(1, 1, 1, 1, 1, 1, 1, 1),
                   mesh_width=0.25, gat_dims=(32, 32, 32, 32, 32, 64, 64))


# ---------------------------------------------------------------- image encoder


class ConvBN(nn.Module):
    """Convolution, batch normalisation, LeakyReLU(0.1)."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride, k // 2, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(self.bn(self.conv(x)), 0.1)


class DarknetBlock(nn.Module):
    """1x1 ConvBN halving the channels, 3x3 ConvBN restoring them, plus the input."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.a = ConvBN(c, max(c // 2, 1), 1)
        self.b = ConvBN(max(c // 2, 1), c, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.b(self.a(x))


class DarknetSet(nn.Module):
    """Stride-2 3x3 ConvBN (halves H and W, changes channels) followed by N DarknetBlocks."""

    def __init__(self, cin: int, cout: int, blocks: int) -> None:
        super().__init__()
        self.down = ConvBN(cin, cout, 3, 2)
        self.blocks = nn.Sequential(*[DarknetBlock(cout) for _ in range(blocks)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.down(x))


def adaptive_pool_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) float32 averaging matrix with torch's adaptive-pool bins, so grids that do
    not divide the feature map (36 rows -> 32 cells) export to ONNX as two MatMuls."""
    m = np.zeros((n_out, n_in), dtype=np.float32)
    for i in range(n_out):
        lo = (i * n_in) // n_out
        hi = -((-(i + 1) * n_in) // n_out)
        m[i, lo:hi] = 1.0 / (hi - lo)
    return m


class PredictionBlock(nn.Module):
    """Feature map (B, C, h, w) -> cell embeddings (B, rows * cols, dim), row-major cells."""

    def __init__(self, cin: int, dim: int, in_hw: tuple[int, int], grid: tuple[int, int]) -> None:
        super().__init__()
        self.register_buffer("pool_rows", torch.from_numpy(adaptive_pool_matrix(in_hw[0], grid[0])))
        self.register_buffer("pool_cols_t", torch.from_numpy(adaptive_pool_matrix(in_hw[1], grid[1]).T.copy()))
        # No batch norm here: on the coarse grids (1 or 2 cells) it would normalise over a
        # handful of values per batch and erase what distinguishes one image from another.
        self.mix = nn.Conv2d(cin, cin, 1)
        self.out = nn.Conv2d(cin, dim, 1)
        self.grid = grid

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = torch.matmul(self.pool_rows, torch.matmul(x, self.pool_cols_t))
        y = self.out(F.leaky_relu(self.mix(pooled), 0.1))
        b, d = y.shape[0], y.shape[1]
        return y.reshape(b, d, self.grid[0] * self.grid[1]).transpose(1, 2)


def _conv_out(n: int) -> int:
    return (n + 1) // 2  # 3x3, stride 2, padding 1


class ImageEncoder(nn.Module):
    """RGB-D (B, 4, H, W) -> seven tensors (B, cells_l, dim_l), coarsest level first.

    Level l is predicted from the feature map whose resolution is the smallest one at least
    as fine as its grid: the finest grid from the deepest map that still has >= its rows/cols.
    """

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg

        def ch(c: float) -> int:
            return max(4, int(round(min(c, cfg.channel_cap) * cfg.width / 4)) * 4)

        self.stem = ConvBN(4, ch(32), 3)
        sets, chans, sizes = [], [], []
        cin, hw = ch(32), (cfg.height, cfg.width_px)
        for i, n in enumerate(cfg.set_blocks):
            cout = ch(64 * 2 ** i)
            sets.append(DarknetSet(cin, cout, n))
            hw = (_conv_out(hw[0]), _conv_out(hw[1]))
            chans.append(cout)
            sizes.append(hw)
            cin = cout
        self.sets = nn.ModuleList(sets)
        # For each level, the deepest set whose map is at least as large as the grid.
        self.source: list[int] = []
        heads = []
        for grid, dim in zip(cfg.level_shapes, cfg.level_dims, strict=False):
            ok = [i for i, s in enumerate(sizes) if s[0] >= grid[0] and s[1] >= grid[1]]
            src = ok[-1]
            self.source.append(src)
            heads.append(PredictionBlock(chans[src], dim, sizes[src], grid))
        self.heads = nn.ModuleList(heads)

    def forward(self, rgbd: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(rgbd)
        feats = []
        for s in self.sets:
            x = s(x)
            feats.append(x)
        return [head(feats[src]) for head, src in zip(self.heads, self.source, strict=True)]


# ---------------------------------------------------------------- mesh encoder


class GATLayer(nn.Module):
    """Multi-head graph attention with self-loops (the paper's Eq. 1-2).

    z = W h; a_ij = LeakyReLU(a_dst . z_i + a_src . z_j) (= W_a (z_i || z_j) split in two);
    alpha = softmax over N(i) + {i}; h' = ||_heads LeakyReLU(sum_j alpha_ij z_j).
    Neighbours are a padded (N, k) list (-1 = none), which exports with a dynamic N.
    """

    def __init__(self, din: int, dout: int, heads: int) -> None:
        super().__init__()
        if dout % heads:
            raise ValueError("dout must be a multiple of heads")
        self.heads, self.dh = heads, dout // heads
        self.lin = nn.Linear(din, dout, bias=False)
        self.att_dst = nn.Parameter(torch.randn(heads, self.dh) * (1.0 / self.dh ** 0.5))
        self.att_src = nn.Parameter(torch.randn(heads, self.dh) * (1.0 / self.dh ** 0.5))

    def forward(self, h: torch.Tensor, nbr: torch.Tensor, valid: torch.Tensor,
                rows: torch.Tensor | None = None) -> torch.Tensor:
        """h: (M, din) inputs; nbr, valid: (R, k) neighbour rows into h; rows: (R,) the rows
        of h whose outputs are wanted (None = all, R = M)."""
        m = h.shape[0]
        z = self.lin(h).reshape(m, self.heads, self.dh)
        s_dst = (z * self.att_dst).sum(-1)                       # (M, H)
        s_src = (z * self.att_src).sum(-1)                       # (M, H)
        z_self = z if rows is None else z[rows]
        d_self = s_dst if rows is None else s_dst[rows]
        c_self = s_src if rows is None else s_src[rows]
        e_self = F.leaky_relu(d_self + c_self, 0.2)[:, None, :]  # (R, 1, H)
        e_nbr = F.leaky_relu(d_self[:, None, :] + s_src[nbr], 0.2)  # (R, k, H)
        e_nbr = torch.where(valid[:, :, None], e_nbr, torch.full_like(e_nbr, -1e4))
        alpha = torch.softmax(torch.cat([e_self, e_nbr], dim=1), dim=1)  # (R, k+1, H)
        z_all = torch.cat([z_self[:, None], z[nbr]], dim=1)      # (R, k+1, H, D)
        out = (alpha[..., None] * z_all).sum(1)
        return F.leaky_relu(out.reshape(z_self.shape[0], self.heads * self.dh), 0.2)


class GATNorm(nn.Module):
    """LayerNorm then GAT; a residual where the width does not change (trains faster from
    scratch on the CPU; the paper leaves this open)."""

    def __init__(self, din: int, dout: int, heads: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(din)
        self.gat = GATLayer(din, dout, heads)
        self.residual = din == dout

    def forward(self, h: torch.Tensor, nbr: torch.Tensor, valid: torch.Tensor,
                rows: torch.Tensor | None = None) -> torch.Tensor:
        out = self.gat(self.norm(h), nbr, valid, rows)
        if not self.residual:
            return out
        return (h if rows is None else h[rows]) + out


class MeshEncoder(nn.Module):
    """Vertex features (N, 12) + neighbours (N, k) int64 (-1 padded) -> (N, 768) descriptors."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        dims = [max(cfg.gat_heads[i], int(round(d * cfg.mesh_width / cfg.gat_heads[i])) * cfg.gat_heads[i])
                for i, d in enumerate(cfg.gat_dims)]
        self.inp = nn.Linear(NUM_FEATURES, 16)
        blocks, din = [], 16
        for d, h in zip(dims, cfg.gat_heads, strict=False):
            blocks.append(GATNorm(din, d, h))
            din = d
        self.blocks = nn.ModuleList(blocks)
        self.out = nn.Linear(din, sum(cfg.level_dims))

    def forward(self, features: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        valid = neighbours >= 0
        nbr = neighbours.clamp(min=0)
        h = self.inp(features)
        for b in self.blocks:
            h = b(h, nbr, valid)
        return self.out(h)

    def forward_plan(self, features: torch.Tensor, plan: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """The same function evaluated only where needed (training on large meshes).

        features: (M0, 12) of the vertices of plan level 0 (the 7-hop ball of the wanted
        vertices); plan[i] = (rows (M_{i+1},), nbr (M_{i+1}, k)): block i computes the vertices
        at rows of the previous set, whose neighbours (rows into it, -1 = none) are all in it.
        Returns (M_7, 768) for the wanted vertices, equal to forward() on the whole mesh.
        """
        h = self.inp(features)
        for b, (rows, nbr) in zip(self.blocks, plan, strict=False):
            h = b(h, nbr.clamp(min=0), nbr >= 0, rows)
        return self.out(h)


# ---------------------------------------------------------------- heads


class MatchHeads(nn.Module):
    """Level-0 in-image classifier on |f0 - e0|, per-level confidence on |f_assigned - e|
    (levels 1..6), and the offset inside the final cell from (f6 || e6). All single layers,
    as in the paper; they run in numpy at inference (exported to heads.npz)."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        dims = cfg.level_dims
        self.conf = nn.ModuleList([nn.Linear(d, 1) for d in dims])  # conf[0] = in-image
        self.offset = nn.Linear(2 * dims[-1], 2)

    def confidence_logit(self, level: int, f: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        return self.conf[level](torch.abs(f - e)).squeeze(-1)

    def offset_xy(self, f: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.offset(torch.cat([f, e], dim=-1)))

    def to_numpy(self) -> dict[str, np.ndarray]:
        out = {}
        for level, lin in enumerate(self.conf):
            out[f"conf{level}_w"] = lin.weight.detach().cpu().numpy()[0].astype(np.float32)
            out[f"conf{level}_b"] = lin.bias.detach().cpu().numpy().astype(np.float32)
        out["offset_w"] = self.offset.weight.detach().cpu().numpy().astype(np.float32)
        out["offset_b"] = self.offset.bias.detach().cpu().numpy().astype(np.float32)
        return out


@dataclass
class GatsLoc:
    """The three networks of one model, with their configuration."""

    cfg: NetConfig
    image: ImageEncoder = field(init=False)
    mesh: MeshEncoder = field(init=False)
    heads: MatchHeads = field(init=False)

    def __post_init__(self) -> None:
        self.image = ImageEncoder(self.cfg)
        self.mesh = MeshEncoder(self.cfg)
        self.heads = MatchHeads(self.cfg)

    def modules(self) -> list[nn.Module]:
        return [self.image, self.mesh, self.heads]

    def parameters(self):
        for m in self.modules():
            yield from m.parameters()

    def train(self, mode: bool = True) -> GatsLoc:
        for m in self.modules():
            m.train(mode)
        return self

    def eval(self) -> GatsLoc:
        return self.train(False)

    def state_dict(self) -> dict:
        return {"cfg": self.cfg.to_dict(), "image": self.image.state_dict(),
                "mesh": self.mesh.state_dict(), "heads": self.heads.state_dict()}

    @classmethod
    def from_state_dict(cls, state: dict) -> GatsLoc:
        model = cls(NetConfig.from_dict(state["cfg"]))
        model.image.load_state_dict(state["image"])
        model.mesh.load_state_dict(state["mesh"])
        model.heads.load_state_dict(state["heads"])
        return model


