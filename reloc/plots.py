"""Evaluation figures (matplotlib, Agg): the trajectory plot of Jo et al. Fig. 5 and error CDFs."""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from fusionloc.atomic import atomic_path

Array = NDArray[np.float64]


def _figure(ncols: int = 1, size: tuple[float, float] = (6.4, 5.2)):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, ncols, figsize=size, squeeze=False)
    return plt, fig, axes[0]


def _save(plt, fig, path: str | os.PathLike[str]) -> None:
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


def plane_axes(positions_m: Array) -> tuple[int, int]:
    """The two world axes (indices) along which ``positions_m`` (N,3) spread most: the map plane."""
    spread = np.ptp(positions_m, axis=0)
    first, second = np.argsort(spread)[::-1][:2]
    return int(min(first, second)), int(max(first, second))


def plot_trajectory(path: str | os.PathLike[str], gt_m: Array, posenet_m: Array, filtered_m: Array | None = None,
                    train_m: Array | None = None, title: str = "", raw_label: str = "PoseNet",
                    extra_m: Mapping[str, Array] | None = None) -> None:
    """Top view of positions (N,3): training trajectory, test ground truth, PoseNet, filtered (Fig. 5),
    and further labelled estimates (the filter with the map, ICP)."""
    i, j = plane_axes(gt_m if train_m is None or not len(train_m) else np.concatenate([gt_m, train_m]))
    plt, fig, (ax,) = _figure()
    if train_m is not None and len(train_m):
        ax.plot(train_m[:, i], train_m[:, j], ".", color="0.75", ms=2, label="training trajectory")
    ax.plot(posenet_m[:, i], posenet_m[:, j], ".", color="tab:red", ms=3, label=raw_label)
    ax.plot(gt_m[:, i], gt_m[:, j], "-", color="black", lw=1.5, label="ground truth")
    if filtered_m is not None:
        ax.plot(filtered_m[:, i], filtered_m[:, j], "-", color="tab:blue", lw=1.2, label="particle filter")
    for (label, positions), colour in zip((extra_m or {}).items(), ("tab:green", "tab:orange", "tab:purple"),
                                          strict=False):
        ax.plot(positions[:, i], positions[:, j], "-", color=colour, lw=1.0, label=label)
    names = "xyz"
    ax.set_xlabel(f"{names[i]} (m)")
    ax.set_ylabel(f"{names[j]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)
    _save(plt, fig, path)


def plot_error_cdf(path: str | os.PathLike[str], translation_m: Mapping[str, Array],
                   rotation_deg: Mapping[str, Array]) -> None:
    """Cumulative distributions of translation and rotation errors, one curve per label."""
    plt, fig, (ax_t, ax_r) = _figure(ncols=2, size=(10.0, 4.2))
    for ax, series, unit in ((ax_t, translation_m, "translation error (m)"), (ax_r, rotation_deg,
                                                                               "rotation error (deg)")):
        upper = 0.0
        for label, errors in series.items():
            e = np.sort(np.asarray(errors, dtype=np.float64))
            ax.step(e, np.arange(1, len(e) + 1) / len(e), where="post", label=label)
            upper = max(upper, float(np.percentile(e, 90)))
        # gross outliers would squeeze the curves: show up to 1.5 x the largest 90th percentile
        ax.set_xlim(0, 1.5 * upper if upper > 0 else 1.0)
        ax.set_xlabel(unit)
        ax.set_ylabel("fraction of frames")
        ax.set_ylim(0, 1)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize="small")
    _save(plt, fig, path)


def plot_error_time(path: str | os.PathLike[str], time_s: Array, translation_m: Mapping[str, Array],
                    rotation_deg: Mapping[str, Array]) -> None:
    """Translation and rotation errors over time (s from the first frame), one curve per label, log scale."""
    plt, fig, (ax_t, ax_r) = _figure(ncols=2, size=(10.0, 4.2))
    for ax, series, unit in ((ax_t, translation_m, "translation error (m)"), (ax_r, rotation_deg,
                                                                               "rotation error (deg)")):
        for label, errors in series.items():
            ax.plot(time_s, np.maximum(np.asarray(errors, dtype=np.float64), 1e-4), lw=1.0, label=label)
        ax.set_yscale("log")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(unit)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    _save(plt, fig, path)


def plot_learning_curve(path: str | os.PathLike[str], curves: Mapping[tuple[str, str], tuple[Array, Array]],
                        title: str, xlabel: str = "training frames", target_m: float | None = None) -> None:
    """Median translation error (m, log scale) against ``xlabel`` (training frames or CPU minutes, log 2
    scale), one line (x, error) per (key, split): a colour per key (a method, or a method and an input
    size), a line style per split; NaN points are left out; a grey line at ``target_m``."""
    plt, fig, (ax,) = _figure(size=(8.8, 4.6))
    keys = list(dict.fromkeys(key for key, _ in curves))
    splits = list(dict.fromkeys(split for _, split in curves))
    styles = ("-", "--", ":", "-.")
    for (key, split), (x, values) in curves.items():
        ok = np.isfinite(values)
        ax.plot(x[ok], values[ok], marker="o", color=f"C{keys.index(key) % 10}",
                linestyle=styles[splits.index(split) % len(styles)], label=f"{key}, {split}")
    if target_m is not None:
        ax.axhline(target_m, color="grey", linewidth=1.0, label=f"target {target_m:g} m")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("median translation error (m)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    _save(plt, fig, path)
