"""Figures of a run and of the place benchmark, from plain arrays (matplotlib, Agg backend, no display).

Every function writes one PNG of a fixed pixel size (figure inches x DPI, no tight cropping, so a
report can lay them out and a test can check them) and returns its path. Positions are (N,3) in
metres, all in one frame (the results folder's: the dataset's ground-truth frame).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

DPI = 100
TRAJECTORY_SIZE = (800, 640)  # pixels, width x height
ERROR_SIZE = (800, 400)
PR_SIZE = (520, 480)
HEATMAP_DPI = 110
COLORS = {"gt": "black", "before": "tab:orange", "after": "tab:blue", "accepted": "tab:green",
          "rejected": "tab:red"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: never needs a display
    import matplotlib.pyplot as plt

    return plt


def _figure(size: tuple[int, int]):
    plt = _pyplot()
    fig = plt.figure(figsize=(size[0] / DPI, size[1] / DPI), dpi=DPI)
    return plt, fig


def _save(plt, fig, path: Path, dpi: int = DPI) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def top_view_axes(*positions: np.ndarray | None) -> tuple[int, int]:
    """The two axes of the plane of motion: all but the one along which the positions spread least
    (KITTI's camera frame has y down, so a KITTI run is drawn in x-z)."""
    pts = np.concatenate([p for p in positions if p is not None and len(p)])
    spread = np.ptp(pts, axis=0)
    a, b = sorted(i for i in range(3) if i != int(np.argmin(spread)))
    return a, b


def plot_trajectories(path: Path, before: np.ndarray, after: np.ndarray, gt: np.ndarray | None = None,
                      loops: list[tuple[int, int, bool]] = (), title: str = "") -> Path:
    """Top view of the odometry (before loop closure), the optimised trajectory (after) and ground
    truth, with loops as thin lines between the optimised positions of their scans.

    before, after, gt: (N,3) positions per scan; loops: (query scan, match scan, accepted).
    """
    plt, fig = _figure(TRAJECTORY_SIZE)
    ax = fig.add_subplot(1, 1, 1)
    a, b = top_view_axes(before, after, gt)
    for accepted in (False, True):
        segs = [(after[q], after[m]) for q, m, ok in loops if ok == accepted and max(q, m) < len(after)]
        for i, (p, r) in enumerate(segs):
            ax.plot([p[a], r[a]], [p[b], r[b]], color=COLORS["accepted" if accepted else "rejected"],
                    lw=0.6, alpha=0.6, label=(f"{'accepted' if accepted else 'rejected'} loops ({len(segs)})"
                                              if i == 0 else None))
    if gt is not None:
        ax.plot(gt[:, a], gt[:, b], color=COLORS["gt"], lw=1.4, label="ground truth")
    ax.plot(before[:, a], before[:, b], color=COLORS["before"], lw=1.2, ls="--", label="odometry (before)")
    ax.plot(after[:, a], after[:, b], color=COLORS["after"], lw=1.2, label="optimised (after)")
    ax.plot(*after[0, [a, b]], "o", color="black", ms=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{'xyz'[a]} (m)"), ax.set_ylabel(f"{'xyz'[b]} (m)")
    ax.set_title(title or "trajectories, top view (first pose anchored)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _save(plt, fig, path)


def plot_error_along_distance(path: Path, distance: np.ndarray, before: np.ndarray | None,
                              after: np.ndarray, title: str = "") -> Path:
    """Position error (m) per scan against ground-truth distance travelled (m), before and after."""
    plt, fig = _figure(ERROR_SIZE)
    ax = fig.add_subplot(1, 1, 1)
    if before is not None:
        ax.plot(distance, before, color=COLORS["before"], lw=1.0, label="odometry (before)")
    ax.plot(distance, after, color=COLORS["after"], lw=1.0, label="optimised (after)")
    ax.set_xlabel("distance travelled (m)"), ax.set_ylabel("position error (m)")
    ax.set_ylim(bottom=0)
    ax.set_title(title or "position error after SE(3) alignment", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return _save(plt, fig, path)


def plot_precision_recall(path: Path, precision: np.ndarray, recall: np.ndarray,
                          best: tuple[float, float, float] | None = None, title: str = "") -> Path:
    """Loop retrieval precision against recall over the descriptor-distance sweep.

    best: (recall, precision, F1) of the F1max operating point, marked when given.
    """
    plt, fig = _figure(PR_SIZE)
    ax = fig.add_subplot(1, 1, 1)
    if len(recall):
        ax.plot(recall, precision, color=COLORS["after"], lw=1.4, marker=".", ms=3, clip_on=False)
    if not len(recall) or not np.max(recall) > 0:
        ax.text(0.5, 0.5, "no true top-1 match" if len(recall) else "no retrieval", ha="center", va="center",
                transform=ax.transAxes)
    if best is not None:
        ax.plot([best[0]], [best[1]], "o", color=COLORS["rejected"], label=f"F1max {best[2]:.2f}")
        ax.legend(loc="lower left", fontsize=8)
    ax.set_xlim(0, 1.02), ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall"), ax.set_ylabel("precision")
    ax.set_title(title or "loop retrieval precision-recall", fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(plt, fig, path)


def heatmap_pixels(n_shifts: int, n_turns: int) -> tuple[int, int]:
    """(width, height) in pixels of a recall heat map with this many rows (shifts) and columns (turns)."""
    return (round((1.1 * n_turns + 2.2) * HEATMAP_DPI), round((0.6 * n_shifts + 1.8) * HEATMAP_DPI))


def plot_recall_heatmap(path: Path, grid: np.ndarray, shifts_m, turns_deg, title: str) -> Path:
    """Recall (0..1) per cell of grid (len(shifts_m), len(turns_deg)), shifts as rows, turns as columns."""
    plt = _pyplot()
    w, h = heatmap_pixels(len(shifts_m), len(turns_deg))
    fig, ax = plt.subplots(figsize=(w / HEATMAP_DPI, h / HEATMAP_DPI), dpi=HEATMAP_DPI)
    im = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="viridis", origin="lower", aspect="auto")
    for (i, j), v in np.ndenumerate(grid):
        ax.text(j, i, f"{v:.2f}", ha="center", va="center", color="white" if v < 0.6 else "black", fontsize=9)
    ax.set_xticks(range(len(turns_deg)), [f"{a:g}" for a in turns_deg])
    ax.set_yticks(range(len(shifts_m)), [f"{d:g}" for d in shifts_m])
    ax.set_xlabel("turn (deg)"), ax.set_ylabel("shift (m)")
    ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=ax, label="recall@1")
    fig.tight_layout()
    return _save(plt, fig, path, dpi=HEATMAP_DPI)
