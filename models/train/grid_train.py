"""`reloc train-grid`: train the generic grid encoder with a dense InfoNCE between camera frames
and renders of the same room (background-friendly: progress with an ETA, a checkpoint every few
minutes and at the time limit, resumes when run again with the same --out, exports ONNX).

    reloc train-grid --data data/enc-train ../shared/data/7scenes-redkitchen --out data/runs/grid \
        --time-limit 10800 --export models/gatsloc-grid
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True, help="dataset roots (7-Scenes: its train half only)")
    parser.add_argument("--val-data", nargs="*", default=[], help="rooms for the validation pairs (never trained)")
    parser.add_argument("--out", required=True, help="run directory (checkpoint, log, curve)")
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--batch", type=int, default=4, help="pairs per step")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--tau", type=float, default=0.07, help="InfoNCE temperature")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--bf16", action="store_true", help="bfloat16 autocast (AMX)")
    parser.add_argument("--tiny", action="store_true", help="the tiny network (tests)")
    parser.add_argument("--checkpoint-every", type=float, default=300.0, help="seconds")
    parser.add_argument("--time-limit", type=float, default=None, help="stop (and checkpoint) after N seconds")
    parser.add_argument("--val-pairs", type=int, default=48)
    parser.add_argument("--val-rooms", type=int, default=0, help="hold the last N rooms of --data out for validation")
    parser.add_argument("--warmup", type=int, default=200, help="steps of linear learning-rate warm-up")
    parser.add_argument("--export", default=None, help="model folder to write grid_encoder.onnx into")
    parser.add_argument("--seed", type=int, default=0)


def info_nce(fa: torch.Tensor, fb: torch.Tensor, rows: torch.Tensor, tau: float
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Both directions: each listed cell of a against every cell of b and back.
    fa, fb: (D, Na), (D, Nb) unit columns; rows: (N, 2) int64 (cell in a, cell in b).
    Returns the loss and the share of a's cells whose best b cell is the right one."""
    import torch.nn.functional as F

    qa, qb = fa[:, rows[:, 0]].T, fb[:, rows[:, 1]].T            # (N, D)
    logits_ab = qa @ fb / tau                                    # (N, Nb)
    logits_ba = qb @ fa / tau                                    # (N, Na)
    loss = 0.5 * (F.cross_entropy(logits_ab, rows[:, 1]) + F.cross_entropy(logits_ba, rows[:, 0]))
    acc = (logits_ab.argmax(dim=1) == rows[:, 1]).float().mean()
    return loss, acc


def batch_loss(net, pairs, tau: float, bf16: bool):  # type: ignore[no-untyped-def]
    xa = torch.from_numpy(np.concatenate([p.a.x for p in pairs]))
    xb = torch.from_numpy(np.concatenate([p.b.x for p in pairs]))
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        fine, coarse = net(torch.cat([xa, xb]))
    fine, coarse = fine.float(), coarse.float()
    n = len(pairs)
    losses, accs = [], []
    for i, p in enumerate(pairs):
        for grid, rows, weight in ((fine, p.fine, 1.0), (coarse, p.coarse, 0.5)):
            if len(rows) < 4:
                continue
            d = grid.shape[1]
            loss, acc = info_nce(grid[i].reshape(d, -1), grid[n + i].reshape(d, -1), torch.from_numpy(rows), tau)
            losses.append(weight * loss)
            if weight == 1.0:
                accs.append(acc)
    return torch.stack(losses).sum() / n, torch.stack(accs).mean()


def run(args: argparse.Namespace) -> int:
    from core.progress import Progress
    from models.train.grid import GridConfig, GridNet, export_onnx
    from models.train.grid_pairs import PairSampler, rooms_of

    torch.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    ckpt_path = os.path.join(args.out, "checkpoint.pt")
    log_path = os.path.join(args.out, "log.jsonl")
    cfg = GridConfig.tiny() if args.tiny else GridConfig()
    net = GridNet(cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    step, elapsed_before = 0, 0.0
    if os.path.exists(ckpt_path):
        state = torch.load(ckpt_path, weights_only=False)
        net = GridNet(GridConfig.from_dict(state["config"]))
        net.load_state_dict(state["model"])
        opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
        opt.load_state_dict(state["optimizer"])
        step, elapsed_before = int(state["step"]), float(state.get("elapsed", 0.0))
        print(f"resumed {ckpt_path} at step {step}", flush=True)
    rooms = rooms_of(args.data)
    val_rooms = rooms_of(args.val_data) if args.val_data else []
    if args.val_rooms:
        val_rooms, rooms = val_rooms + rooms[-args.val_rooms:], rooms[:-args.val_rooms]
    print(f"{len(rooms)} rooms, {sum(len(r.frames) for r in rooms)} frames; {len(val_rooms)} validation rooms",
          flush=True)
    # one process draws pairs (mesh loading, ray casting) while this one trains
    loader = torch.utils.data.DataLoader(_Pairs(rooms, args.seed + step), batch_size=None, num_workers=1,
                                         prefetch_factor=4, collate_fn=lambda p: p, persistent_workers=True)
    pair_stream = iter(loader)
    val_pairs = []
    if val_rooms:
        vs = PairSampler(val_rooms, seed=12345)
        val_pairs = [vs.draw() for _ in range(args.val_pairs)]

    def validate() -> float:
        net.eval()
        with torch.no_grad():
            accs = [float(batch_loss(net, val_pairs[i:i + args.batch], args.tau, args.bf16)[1])
                    for i in range(0, len(val_pairs), args.batch)]
        net.train()
        return float(np.mean(accs)) if accs else float("nan")

    def save(t_run: float) -> None:
        torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "step": step,
                    "config": net.cfg.to_dict(), "elapsed": elapsed_before + t_run}, ckpt_path + ".tmp")
        os.replace(ckpt_path + ".tmp", ckpt_path)

    progress = Progress(args.steps, "train-grid", every=10.0, start=step)
    t0 = time.monotonic()
    last_ckpt = t0
    run_loss, run_acc = [], []
    net.train()
    with open(log_path, "a") as log:
        while step < args.steps:
            pairs = [next(pair_stream) for _ in range(args.batch)]
            # linear warm-up, then cosine by the larger of the step and the time budget's share
            done = step / args.steps
            if args.time_limit:
                done = max(done, (time.monotonic() - t0) / args.time_limit)
            lr = args.lr * min(1.0, (step + 1) / args.warmup) * 0.5 * (1 + np.cos(np.pi * min(done, 1.0)))
            for g in opt.param_groups:
                g["lr"] = lr
            loss, acc = batch_loss(net, pairs, args.tau, args.bf16)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            step += 1
            run_loss.append(loss.item())
            run_acc.append(acc.item())
            progress.update(1, f"lr {lr:.1e} loss {np.mean(run_loss[-50:]):.3f} acc {np.mean(run_acc[-50:]):.3f}")
            now = time.monotonic()
            over = args.time_limit is not None and now - t0 >= args.time_limit
            if now - last_ckpt >= args.checkpoint_every or over or step >= args.steps:
                val = validate() if val_pairs else float("nan")
                log.write(json.dumps({"step": step, "loss": float(np.mean(run_loss)), "acc": float(np.mean(run_acc)),
                                      "val_acc": val, "elapsed_s": elapsed_before + now - t0}) + "\n")
                log.flush()
                run_loss, run_acc = [], []
                save(now - t0)
                last_ckpt = now
                print(f"checkpoint step {step}: val top-1 {val:.3f}", flush=True)
                if args.export:
                    export(net, args.export, step, elapsed_before + now - t0, val, args, export_onnx)
            if over:
                print(f"time limit reached at step {step}", flush=True)
                break
    plot_curve(log_path, os.path.join(args.out, "loss_curve.png"))
    return 0


class _Pairs(torch.utils.data.IterableDataset):
    """An endless stream of pairs for a DataLoader worker."""

    def __init__(self, rooms, seed: int) -> None:  # type: ignore[no-untyped-def]
        super().__init__()
        self.rooms, self.seed = rooms, seed

    def __iter__(self):  # type: ignore[no-untyped-def]
        from models.train.grid_pairs import PairSampler

        return iter(PairSampler(self.rooms, seed=self.seed))


def export(net, folder: str, step: int, elapsed: float, val: float, args: argparse.Namespace,  # type: ignore[no-untyped-def]
           export_onnx) -> None:  # type: ignore[no-untyped-def]
    import copy

    os.makedirs(folder, exist_ok=True)
    meta = {"version": f"grid-{step}", "step": step, "train_s": round(elapsed), "val_top1": val,
            "data": [os.path.basename(os.path.normpath(d)) for d in args.data], "batch": args.batch, "tau": args.tau}
    tmp = os.path.join(folder, "grid_encoder.onnx.tmp")
    export_onnx(copy.deepcopy(net).float(), tmp, meta)
    os.replace(tmp, os.path.join(folder, "grid_encoder.onnx"))
    net.train()


def plot_curve(log_path: str, out: str) -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    rows = [json.loads(line) for line in open(log_path)]
    if not rows:
        return
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    steps = [r["step"] for r in rows]
    ax[0].plot(steps, [r["loss"] for r in rows])
    ax[0].set_xlabel("step")
    ax[0].set_ylabel("InfoNCE")
    ax[1].plot(steps, [r["acc"] for r in rows], label="train")
    ax[1].plot(steps, [r["val_acc"] for r in rows], label="validation rooms")
    ax[1].set_xlabel("step")
    ax[1].set_ylabel("top-1 cell")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
