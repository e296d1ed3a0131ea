"""The training loop with its stages, checkpoints every few minutes and resume.

Stage 1: all training scenes, image and mesh augmentation. Stage 2: the same without mesh
augmentation (continues from stage 1). Stage 3: refinement on one scene (a separate run that
starts from a trained checkpoint, `reloc train --stage 3 --scene NAME --init CKPT`).

One step takes one scene, runs the mesh encoder once over (a region of) its mesh, and the
image encoder over `batch_frames` frames of that scene, so the mesh pass is shared.
"""
from __future__ import annotations

import csv
import json
import math
import os
import signal
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from core.progress import Progress
from methods.paper.preprocess import DEFAULT_NORMALISATION, Normalisation
from models.train.data import CachedFrame, SceneData, layer_plan
from models.train.losses import as_batch, frame_losses, split_levels
from models.train.networks import GatsLoc, NetConfig


@dataclass
class TrainConfig:
    out: str
    steps1: int = 1000
    steps2: int = 300
    steps3: int = 200
    stage: int = 1                 # first stage to run (3 = refinement only)
    batch_frames: int = 4
    patches: int = 16              # per frame, visible and as many unseen
    patch_hops: int = 2
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 50
    max_full_mesh: int = 20000     # above this, the mesh encoder runs only where the batch needs it
    checkpoint_every_s: float = 180.0
    time_limit_s: float | None = None
    seed: int = 0
    threads: int = 2
    image_aug: bool = True
    net: dict = field(default_factory=dict)

    def stage_steps(self) -> list[tuple[int, int]]:
        """(stage, steps) in order, from the configured first stage."""
        all_stages = [(1, self.steps1), (2, self.steps2), (3, self.steps3)]
        if self.stage == 3:
            return [(3, self.steps3)]
        return [(s, n) for s, n in all_stages[:2] if s >= self.stage and n > 0]


# ---------------------------------------------------------------- augmentation


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def mesh_augmentation(up: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(3, 3) random rotation: any angle about `up`, within +-5 degrees about two axes
    perpendicular to it (the paper's z in [-180, 180], x and y in [-5, 5])."""
    a = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-3:
        a = np.cross(up, [0.0, 1.0, 0.0])
    b = np.cross(up, a)
    r = rotation_about(up, rng.uniform(-np.pi, np.pi))
    r = rotation_about(a, np.radians(rng.uniform(-5, 5))) @ r
    return rotation_about(b, np.radians(rng.uniform(-5, 5))) @ r


def augment_features(features: np.ndarray, rotation: np.ndarray | None, rng: np.random.Generator,
                     colour_jitter: bool) -> np.ndarray:
    f = features.copy()
    if rotation is not None:
        f[:, 0:3] = f[:, 0:3] @ rotation.T.astype(np.float32)
        f[:, 3:6] = f[:, 3:6] @ rotation.T.astype(np.float32)
    if colour_jitter:
        gain = rng.uniform(0.85, 1.15, 3).astype(np.float32)
        f[:, 6:9] = np.clip(f[:, 6:9] * gain + rng.uniform(-0.05, 0.05), 0, 1)
    return f


def net_input(color: np.ndarray, depth: np.ndarray, rng: np.random.Generator, augment: bool,
              norm: Normalisation = DEFAULT_NORMALISATION) -> torch.Tensor:
    """(288, 512, 3) uint8 + (288, 512) metres -> (4, 288, 512) normalised, optionally with
    photometric changes (brightness, contrast, channel gains, gamma, blur, noise) and depth
    noise and holes, since queries come from other cameras and lighting."""
    rgb = torch.from_numpy(np.array(color)).float().permute(2, 0, 1) / 255.0
    d = torch.from_numpy(np.array(depth, dtype=np.float32))
    if augment:
        gamma = float(rng.uniform(0.7, 1.4))
        rgb = rgb.clamp(0, 1) ** gamma
        gains = torch.from_numpy(rng.uniform(0.85, 1.15, 3).astype(np.float32))[:, None, None]
        mean = rgb.mean()
        rgb = (rgb - mean) * float(rng.uniform(0.7, 1.3)) + mean * float(rng.uniform(0.6, 1.4))
        rgb = rgb * gains
        if rng.random() < 0.3:
            rgb = F.avg_pool2d(rgb[None], 3, 1, 1, count_include_pad=False)[0]
        rgb = rgb + torch.randn_like(rgb) * float(rng.uniform(0.0, 0.04))
        rgb = rgb.clamp(0, 1)
        valid = d > 0
        d = d * (1.0 + torch.randn_like(d) * 0.01)
        holes = torch.rand(d.shape) < float(rng.uniform(0.0, 0.05))
        d = torch.where(valid & ~holes, d, torch.zeros_like(d))
    out = torch.empty(4, *d.shape)
    for c in range(3):
        out[c] = (rgb[c] - norm.rgb_mean[c]) / norm.rgb_std[c]
    out[3] = (d - norm.depth_mean) / norm.depth_std
    return out


# ---------------------------------------------------------------- sampling


def sample_vertices(frame: CachedFrame, neighbours: np.ndarray, patches: int, hops: int,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vertices of small mesh patches (`hops` rings) around `patches` visible centres and
    `patches` unseen ones. Patches rather than scattered vertices keep the multi-hop ball the
    mesh encoder must evaluate small (it dominates a training step on large meshes); patches
    on visible surfaces also bring occluded and off-image neighbours as hard negatives.
    Returns vertex (S,), visible (S,), cells (S, 7), offset (S, 2)."""
    n_vertices = len(neighbours)
    lab = frame.labels
    row_of = np.full(n_vertices, -1, np.int64)
    row_of[lab.vertex] = np.arange(len(lab))
    centres = []
    if len(lab):
        centres.append(lab.vertex[rng.choice(len(lab), min(patches, len(lab)), replace=False)])
    cand = rng.integers(0, n_vertices, patches * 4)
    centres.append(cand[row_of[cand] < 0][:patches])
    vertex = np.unique(np.concatenate(centres))
    for _ in range(hops):
        nb = neighbours[vertex].reshape(-1)
        vertex = np.union1d(vertex, nb[nb >= 0])
    rows = row_of[vertex]
    visible = rows >= 0
    cells = np.zeros((len(vertex), 7), np.int64)
    offset = np.zeros((len(vertex), 2), np.float32)
    cells[visible] = lab.cells[rows[visible]]
    offset[visible] = lab.offset[rows[visible]]
    return vertex, visible, cells, offset


# ---------------------------------------------------------------- loop


class Trainer:
    def __init__(self, cfg: TrainConfig, scenes: list[SceneData], val: list[SceneData] | None = None,
                 init: str | None = None) -> None:
        self.cfg, self.scenes, self.val = cfg, [s for s in scenes if s.frames], val or []
        if not self.scenes:
            raise ValueError("no training frames")
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.ckpt_path = os.path.join(cfg.out, "checkpoint.pt")
        self.log_path = os.path.join(cfg.out, "loss_log.csv")
        os.makedirs(cfg.out, exist_ok=True)
        self.step, self.stage_index, self.wall = 0, 0, 0.0
        if os.path.isfile(self.ckpt_path):
            self._resume(self.ckpt_path)
            print(f"resumed from {self.ckpt_path} at step {self.step}", flush=True)
        else:
            if init:
                state = torch.load(init, map_location="cpu", weights_only=False)
                self.model = GatsLoc.from_state_dict(state["model"])
            else:
                self.model = GatsLoc(NetConfig.from_dict(cfg.net) if cfg.net else NetConfig())
            self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    # -- persistence
    def _resume(self, path: str) -> None:
        state = torch.load(path, map_location="cpu", weights_only=False)
        self.model = GatsLoc.from_state_dict(state["model"])
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=self.cfg.lr, weight_decay=self.cfg.weight_decay)
        self.opt.load_state_dict(state["optimizer"])
        self.step, self.stage_index, self.wall = state["step"], state["stage_index"], state["wall"]
        self.rng = np.random.default_rng(self.cfg.seed + self.step)
        torch.manual_seed(self.cfg.seed + self.step)
        self._truncate_log()

    def _truncate_log(self) -> None:
        """Drop log rows of steps after the checkpoint (they are about to be redone)."""
        if not os.path.isfile(self.log_path):
            return
        with open(self.log_path) as fh:
            lines = fh.read().splitlines()
        keep = lines[:1] + [line for line in lines[1:] if int(line.split(",", 1)[0]) <= self.step]
        with open(self.log_path, "w") as fh:
            fh.write("\n".join(keep) + "\n")

    def save(self) -> None:
        stages = self.cfg.stage_steps()
        stage = stages[min(self.stage_index, len(stages) - 1)][0]
        state = {"model": self.model.state_dict(), "optimizer": self.opt.state_dict(), "step": self.step,
                 "stage_index": self.stage_index, "stage": stage, "wall": self.wall,
                 "config": asdict(self.cfg)}
        tmp = self.ckpt_path + ".tmp"
        torch.save(state, tmp)
        os.replace(tmp, self.ckpt_path)
        plot_losses(self.log_path, os.path.join(self.cfg.out, "loss_curve.png"))

    # -- one step
    def _mesh_embeddings(self, scene: SceneData, vertices: np.ndarray,
                         augment: bool) -> tuple[torch.Tensor, np.ndarray]:
        """Embeddings (R, 768) of the vertex ids returned (R,) (sorted, a superset of
        `vertices`): the whole mesh when small, else exactly the wanted vertices, evaluated
        layer by layer on their shrinking multi-hop balls."""
        rot = mesh_augmentation(scene.up, self.rng) if augment else None
        if len(scene.vertices) <= self.cfg.max_full_mesh:
            feats = augment_features(scene.features, rot, self.rng, colour_jitter=augment)
            emb = self.model.mesh(torch.from_numpy(feats), torch.from_numpy(scene.neighbours))
            return emb, np.arange(len(scene.vertices))
        wanted = np.unique(vertices)
        ball, plan = layer_plan(scene.neighbours, wanted, len(self.model.mesh.blocks))
        feats = augment_features(scene.features[ball], rot, self.rng, colour_jitter=augment)
        emb = self.model.mesh.forward_plan(torch.from_numpy(feats),
                                           [(torch.from_numpy(r), torch.from_numpy(n)) for r, n in plan])
        return emb, wanted

    def loss_on(self, scene: SceneData, frames: list[CachedFrame], mesh_aug: bool, image_aug: bool) -> dict:
        cfg = self.cfg
        samples = [sample_vertices(fr, scene.neighbours, cfg.patches, cfg.patch_hops, self.rng) for fr in frames]
        union = np.unique(np.concatenate([s[0] for s in samples]))
        emb, region = self._mesh_embeddings(scene, union, mesh_aug)
        rows_of = np.full(len(scene.vertices), -1, np.int64)
        rows_of[region] = np.arange(len(region))
        images = torch.stack([net_input(fr.color, fr.depth, self.rng, image_aug) for fr in frames])
        levels = self.model.image(images)
        dims = self.model.cfg.level_dims
        totals: dict[str, torch.Tensor] = {}
        for b, (vertex, visible, cells, offset) in enumerate(samples):
            batch = as_batch(np.arange(len(vertex)), visible, cells, offset)
            vert = split_levels(emb[torch.from_numpy(rows_of[vertex])], dims)
            out = frame_losses([lv[b] for lv in levels], vert, self.model.heads, batch)
            for k, v in out.items():
                totals[k] = totals.get(k, 0.0) + v / len(frames)
        return totals

    def lr_at(self, step: int, total: int) -> float:
        warm = min(1.0, (step + 1) / max(self.cfg.warmup, 1))
        return self.cfg.lr * warm * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(step / max(total, 1), 1.0))))

    def run(self) -> str:
        cfg = self.cfg
        stages = cfg.stage_steps()
        total = sum(n for _, n in stages)
        start_step = self.step
        prog = Progress(total, "train", every=20.0, start=self.step)
        t_last_ckpt = time.monotonic()
        t_start = time.monotonic()
        wall0 = self.wall
        new_log = not os.path.isfile(self.log_path)
        log = open(self.log_path, "a", newline="")
        writer = csv.writer(log)
        if new_log:
            writer.writerow(["step", "stage", "wall_s", "total", "conf", "sim", "offset", "norm"]
                            + [f"acc{level}" for level in range(7)])
        # the stage follows from the step, so a resume with longer stages carries on
        ends = np.cumsum([n for _, n in stages])
        self.stage_index = int(np.searchsorted(ends, self.step, side="right"))
        self.model.train()
        stop = {"now": False}

        def _on_term(_signum, _frame):  # finish the step, checkpoint, exit: `kill PID` loses nothing
            stop["now"] = True

        previous = signal.signal(signal.SIGTERM, _on_term)
        while self.stage_index < len(stages) and not stop["now"]:
            stage, _ = stages[self.stage_index]
            stage_end = sum(n for _, n in stages[: self.stage_index + 1])
            if self.step >= stage_end:
                self.stage_index += 1
                continue
            scene = self.scenes[self.rng.integers(len(self.scenes))]
            idx = self.rng.choice(len(scene.frames), min(cfg.batch_frames, len(scene.frames)), replace=False)
            for g in self.opt.param_groups:
                g["lr"] = self.lr_at(self.step, total)
            out = self.loss_on(scene, [scene.frames[i] for i in idx], mesh_aug=stage == 1,
                               image_aug=cfg.image_aug)
            self.opt.zero_grad(set_to_none=True)
            out["total"].backward()
            torch.nn.utils.clip_grad_norm_(list(self.model.parameters()), 5.0)
            self.opt.step()
            self.step += 1
            self.wall = wall0 + time.monotonic() - t_start
            row = [self.step, stage, round(self.wall, 1)] + [round(float(out[k].detach()), 5) for k in
                                                             ("total", "conf", "sim", "offset", "norm")]
            row += [round(float(out.get(f"acc{level}", float("nan"))), 4) for level in range(7)]
            writer.writerow(row)
            prog.update(extra=f"stage {stage} loss {float(out['total'].detach()):.3f} acc0 {float(out['acc0']):.2f} "
                              f"acc6 {float(out.get('acc6', float('nan'))):.2f}")
            if time.monotonic() - t_last_ckpt >= cfg.checkpoint_every_s:
                log.flush()
                self.save()
                t_last_ckpt = time.monotonic()
            if cfg.time_limit_s is not None and time.monotonic() - t_start >= cfg.time_limit_s:
                print(f"time limit reached at step {self.step}; resume by running the same command", flush=True)
                break
        signal.signal(signal.SIGTERM, previous)
        log.close()
        self.save()
        if stop["now"]:
            print(f"stopped at step {self.step} (checkpointed); run the same command to resume", flush=True)
            return self.ckpt_path
        if self.val:
            metrics = self.validate()
            with open(os.path.join(cfg.out, "val_metrics.json"), "w") as fh:
                json.dump(metrics, fh, indent=1)
            print("validation:", json.dumps(metrics), flush=True)
        print(f"trained steps {start_step}->{self.step} in {self.wall:.0f} s total wall", flush=True)
        return self.ckpt_path

    @torch.no_grad()
    def validate(self, frames_per_scene: int = 8) -> dict:
        """Teacher-forced accuracies on validation scenes (level-0 classification, sibling
        assignment per level), no augmentation."""
        self.model.eval()
        sums: dict[str, float] = {}
        n = 0
        rng = np.random.default_rng(123)
        for scene in self.val:
            if not scene.frames:
                continue
            idx = rng.choice(len(scene.frames), min(frames_per_scene, len(scene.frames)), replace=False)
            saved, self.rng = self.rng, rng
            for i in idx:
                out = self.loss_on(scene, [scene.frames[i]], mesh_aug=False, image_aug=False)
                for k, v in out.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
                n += 1
            self.rng = saved
        self.model.train()
        return {k: v / max(n, 1) for k, v in sums.items()}


def plot_losses(log_path: str, png_path: str) -> None:
    """Loss curve (total and parts, smoothed) from the CSV log."""
    if not os.path.isfile(log_path):
        return
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # a step redone after an interruption keeps its last record
    rows = list({int(r["step"]): r for r in csv.DictReader(open(log_path))}.values())
    rows.sort(key=lambda r: int(r["step"]))
    if len(rows) < 2:
        return
    step = np.array([int(r["step"]) for r in rows])
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    w = max(1, len(rows) // 50)
    for key in ("total", "conf", "sim", "offset", "norm"):
        y = np.array([float(r[key]) for r in rows])
        ys = np.convolve(y, np.ones(w) / w, mode="valid")
        ax[0].plot(step[w - 1:], ys, label=key)
    ax[0].set_xlabel("step"), ax[0].set_ylabel("loss"), ax[0].legend(), ax[0].set_yscale("log")
    for key in [f"acc{level}" for level in range(7)]:
        y = np.array([float(r[key]) for r in rows])
        ys = np.convolve(np.nan_to_num(y), np.ones(w) / w, mode="valid")
        ax[1].plot(step[w - 1:], ys, label=key)
    ax[1].set_xlabel("step"), ax[1].set_ylabel("train accuracy (teacher-forced)"), ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)
