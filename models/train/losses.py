"""The four GATs-Loc losses (the paper's Eq. 4): confidence cross-entropy L_c, triplet
similarity over sibling sub-cells L_s, offset MSE on correctly assigned final vertices L_o,
and the embedding-norm regulariser L_n; L = L_c + 2 L_s + 15 L_o + 0.2 L_n.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from core.geometry import NUM_LEVELS, children_table, parent_cell
from models.train.networks import MatchHeads

# margin^l for levels 1..6
MARGINS: tuple[float, ...] = (0.35, 0.3, 0.25, 0.2, 0.15, 0.1)
LAMBDA_S, LAMBDA_O, LAMBDA_N = 2.0, 15.0, 0.2


@dataclass
class FrameBatch:
    """Sampled vertices of one frame, all as tensors.

    vertex: (S,) int64 rows into the mesh embeddings; visible: (S,) bool;
    cells: (S, 7) int64 true cell per level (rows of invisible vertices are ignored);
    offset: (S, 2) float32 true offset in the finest cell.
    """

    vertex: torch.Tensor
    visible: torch.Tensor
    cells: torch.Tensor
    offset: torch.Tensor


# .copy(): the table is read-only
_SIBLINGS = [None] + [torch.from_numpy(children_table(level - 1).copy()) for level in range(1, NUM_LEVELS)]


def siblings(cells: torch.Tensor, level: int) -> torch.Tensor:
    """(P,) cells at `level` -> (P, c) all children of each one's parent (itself included)."""
    parent = torch.from_numpy(parent_cell(cells.numpy(), level))
    return _SIBLINGS[level][parent]


def frame_losses(cells_emb: list[torch.Tensor], vert_emb: list[torch.Tensor], heads: MatchHeads,
                 batch: FrameBatch, negatives_all_cells: bool = True) -> dict[str, torch.Tensor]:
    """Losses and accuracies of one frame.

    cells_emb[l]: (cells_l, dim_l) the frame's cell embeddings; vert_emb[l]: (S, dim_l) the
    sampled vertices' embeddings at level l (rows as in `batch`).
    """
    vis = batch.visible
    pos = torch.nonzero(vis).squeeze(1)
    neg = torch.nonzero(~vis).squeeze(1)
    zero = cells_emb[0].sum() * 0.0
    out: dict[str, torch.Tensor] = {}

    logit0 = heads.confidence_logit(0, cells_emb[0][0:1], vert_emb[0])
    l_c = F.binary_cross_entropy_with_logits(logit0, vis.float())
    with torch.no_grad():
        out["acc0"] = ((logit0 > 0) == vis).float().mean()
    l_s, l_o = zero, zero
    for level in range(1, NUM_LEVELS):
        f, e = cells_emb[level], vert_emb[level]
        if len(pos):
            true = batch.cells[pos, level]
            sib = siblings(true, level)                                   # (P, c)
            d = torch.linalg.vector_norm(f[sib] - e[pos][:, None, :], dim=-1)  # (P, c)
            is_true = sib == true[:, None]
            d_true = d[is_true].reshape(-1, 1)
            hinge = F.relu(d_true - d + MARGINS[level - 1]) * (~is_true)
            l_s = l_s + hinge.sum(1).mean()
            assigned = torch.gather(sib, 1, d.argmin(1, keepdim=True)).squeeze(1)
            correct = assigned == true
            logits = [heads.confidence_logit(level, f[assigned], e[pos])]
            labels = [correct.float()]
            with torch.no_grad():
                out[f"acc{level}"] = correct.float().mean()
            if level == NUM_LEVELS - 1 and bool(correct.any()):
                ok = pos[correct]
                pred = heads.offset_xy(f[true[correct]], e[ok])
                l_o = ((pred - batch.offset[ok]) ** 2).sum(1).mean()
        else:
            logits, labels = [], []
        if negatives_all_cells and len(neg):
            with torch.no_grad():
                nearest = torch.cdist(e[neg].detach(), f.detach()).argmin(1)
            logits.append(heads.confidence_logit(level, f[nearest], e[neg]))
            labels.append(torch.zeros(len(neg)))
        if logits:
            l_c = l_c + F.binary_cross_entropy_with_logits(torch.cat(logits), torch.cat(labels))
    l_n = zero
    for level in range(NUM_LEVELS):
        l_n = l_n + torch.linalg.vector_norm(vert_emb[level], dim=1).mean() \
            + torch.linalg.vector_norm(cells_emb[level], dim=1).mean()
    total = l_c + LAMBDA_S * l_s + LAMBDA_O * l_o + LAMBDA_N * l_n
    out.update(total=total, conf=l_c.detach(), sim=l_s.detach(), offset=l_o.detach(), norm=l_n.detach())
    return out


def split_levels(x: torch.Tensor, dims: tuple[int, ...]) -> list[torch.Tensor]:
    """(S, 768) -> per-level views (S, dim_l)."""
    return list(torch.split(x, list(dims), dim=1))


def as_batch(vertex: np.ndarray, visible: np.ndarray, cells: np.ndarray, offset: np.ndarray) -> FrameBatch:
    return FrameBatch(torch.from_numpy(vertex.astype(np.int64)), torch.from_numpy(visible.astype(bool)),
                      torch.from_numpy(cells.astype(np.int64)), torch.from_numpy(offset.astype(np.float32)))
