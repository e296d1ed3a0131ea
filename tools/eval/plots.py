"""PNG plots of an evaluation: error CDFs per method and confidence against error."""
from __future__ import annotations

import os

import numpy as np


def _errors(records: list[dict], key: str) -> np.ndarray:
    """Per-frame errors with frames without a pose as +inf (the CDF then tops out at the
    fraction of frames with a pose, as in RIO10's plots)."""
    vals = np.array([r.get(key, np.nan) for r in records], dtype=np.float64)
    return np.where(np.isfinite(vals), vals, np.inf)


def write_plots(records_by_method: dict[str, list[dict]], out_dir: str) -> list[str]:
    """Write cdf_translation.png, cdf_rotation.png, confidence_vs_error.png; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for key, label, limit, thresh, fname in (
            ("translation_error_m", "translation error (m)", 0.5, 0.05, "cdf_translation.png"),
            ("rotation_error_deg", "rotation error (deg)", 20.0, 5.0, "cdf_rotation.png")):
        fig, ax = plt.subplots(figsize=(6, 4))
        for name, recs in records_by_method.items():
            if not recs:
                continue
            err = np.sort(_errors(recs, key))
            frac = np.arange(1, len(err) + 1) / len(err)
            shown = np.isfinite(err)
            ax.step(np.concatenate([[0.0], err[shown]]), np.concatenate([[0.0], frac[shown]]), where="post",
                    label=f"{name} ({len(recs)} frames)")
        ax.axvline(thresh, color="grey", linestyle="--", linewidth=0.8)
        ax.set_xlim(0, limit)
        ax.set_ylim(0, 1)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of frames")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
        path = os.path.join(out_dir, fname)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, recs in records_by_method.items():
        conf = np.array([r.get("confidence", 0.0) for r in recs], dtype=np.float64)
        err = _errors(recs, "translation_error_m")
        shown = np.isfinite(err)
        ax.scatter(np.maximum(err[shown], 1e-3), conf[shown], s=8, alpha=0.6, label=name)
    ax.axvline(0.05, color="grey", linestyle="--", linewidth=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("translation error (m, log)")
    ax.set_ylabel("confidence")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    path = os.path.join(out_dir, "confidence_vs_error.png")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    paths.append(path)
    return paths
