"""PNG plots of scene flow: point cloud plus predicted vs ground-truth trajectories (matplotlib Agg)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _time_colours(n_steps: int) -> np.ndarray:
    return plt.get_cmap("viridis")(np.linspace(0.0, 1.0, n_steps))


def _draw_sample(ax, cloud, cloud_mask, starts, pred, target, qmask, max_points: int):
    pts = cloud[cloud_mask]
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(int)]
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=np.clip(pts[:, 3:6], 0, 1), s=1, alpha=0.3,
               depthshade=False)
    colours = _time_colours(pred.shape[1] + 1)
    for q in np.flatnonzero(qmask):
        gt = np.concatenate([starts[q][None], target[q]], 0)
        pr = np.concatenate([starts[q][None], pred[q]], 0)
        ax.plot(gt[:, 0], gt[:, 1], gt[:, 2], "--", color="0.4", lw=0.8)
        for t in range(len(pr) - 1):
            ax.plot(pr[t:t + 2, 0], pr[t:t + 2, 1], pr[t:t + 2, 2], color=colours[t + 1], lw=1.2)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def plot_flows(path: str | os.PathLike, clouds: np.ndarray, cloud_masks: np.ndarray,
               starts: np.ndarray, preds: np.ndarray, targets: np.ndarray, qmasks: np.ndarray,
               titles: Optional[Sequence[str]] = None, max_points: int = 2000) -> Path:
    """Write one PNG with a 3-D panel per sample, written atomically (tmp + rename).

    clouds (S, N, 7) (xyz m, rgb), cloud_masks (S, N), starts (S, Q, 3), preds and targets
    (S, Q, T, 3) absolute positions (m), qmasks (S, Q). Predicted trajectories are coloured by
    time (viridis, early = dark), ground truth is dashed grey.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(clouds)
    fig = plt.figure(figsize=(4.5 * n, 4.5))
    for i in range(n):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        _draw_sample(ax, clouds[i], cloud_masks[i].astype(bool), starts[i], preds[i], targets[i],
                     qmasks[i].astype(bool), max_points)
        if titles is not None:
            ax.set_title(titles[i], fontsize=9)
    return save_figure(fig, path, dpi=90)


def save_figure(fig, path: str | os.PathLike, dpi: int = 100) -> Path:
    """Write ``fig`` to ``path`` (PNG) atomically (tmp + rename) and close it."""
    path = Path(path)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def plot_flow_errors(path: str | os.PathLike, groups: Sequence[tuple[str, dict]],
                     metrics: Sequence[str], title: str = "") -> Path:
    """Figure 3's shape: grouped bars (log scale) of ``metrics`` (names ending in _cm) per
    group (("all" or "task#setting", {metric: cm}), a missing metric left out)."""
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(groups) + 2), 3.6))
    width = 0.8 / len(metrics)
    x = np.arange(len(groups))
    for i, k in enumerate(metrics):
        vals = [m.get(k, np.nan) for _, m in groups]
        ax.bar(x + (i - (len(metrics) - 1) / 2) * width, vals, width,
               label=k.replace("_cm", "").replace("box", "in-box").replace("_", " "))
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels([g for g, _ in groups], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("cm (log scale)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    return save_figure(fig, path)
