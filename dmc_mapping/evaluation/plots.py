"""PNG figures of the experiments (matplotlib's Agg canvas, no display, no pyplot global state).

Each function draws one figure from plain arrays/results and writes it to ``path``, so the report
and a user's notebook can call them alike.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

#: one colour per strategy, reused wherever a strategy is drawn (the paper's figure order)
STRATEGY_COLOURS = {"distance": "#7f7f7f", "memorability": "#ff7f0e", "context": "#1f77b4", "dmc": "#2ca02c"}
REASON_COLOURS = {"distance": "#7f7f7f", "memorability": "#ff7f0e", "context": "#1f77b4"}


def _figure(width: float, height: float) -> Figure:
    figure = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def class_colours(classes: Sequence[str]) -> dict[str, Any]:
    """A stable colour per class name (tab10 in the given order, grey for ``undefined``)."""
    palette = colormaps["tab10"]
    named = [c for c in classes if c != "undefined"]
    colours: dict[str, Any] = {name: palette(i % 10) for i, name in enumerate(named)}
    colours["undefined"] = (0.6, 0.6, 0.6, 1.0)
    return colours


def inclusion_curves(result: Mapping[str, Any], path: Path, title: str) -> None:
    """Scene-class inclusion (%) against the share of the map each strategy sources (Figs. 7/8)."""
    figure = _figure(6.4, 4.2)
    axes = figure.subplots()
    for strategy, colour in STRATEGY_COLOURS.items():
        rows = result.get(strategy)
        if not rows:
            continue
        share = np.asarray([100.0 * r["share"] for r in rows])
        mean = np.asarray([r["inclusion_mean"] for r in rows], dtype=float)
        std = np.asarray([r["inclusion_std"] for r in rows], dtype=float)
        axes.plot(share, mean, marker="o", color=colour, label=strategy)
        axes.fill_between(share, mean - std, mean + std, color=colour, alpha=0.15, linewidth=0)
    axes.set_xlabel("share of the map sourced by the strategy (%)")
    axes.set_ylabel("scene-class frames included (%)")
    axes.set_ylim(0, 105)
    axes.set_title(title)
    axes.grid(alpha=0.3)
    axes.legend()
    figure.savefig(path)


def trajectory(positions: np.ndarray, keyframes: np.ndarray, reasons: Sequence[str], scene_classes: Sequence[str],
               classes: Sequence[str], path: Path, title: str) -> None:
    """The route (grey) and its keyframes, coloured by why they were taken and by scene class."""
    figure = _figure(11.0, 4.6)
    by_reason, by_class = figure.subplots(1, 2)
    colours = class_colours(classes)
    keyframes = np.asarray(keyframes, dtype=float).reshape(-1, 3)
    reasons = np.asarray(reasons, dtype=str)
    scene_classes = np.asarray(scene_classes, dtype=str)
    for axes, subtitle in ((by_reason, "keyframes by reason"), (by_class, "keyframes by scene class")):
        axes.plot(positions[:, 0], positions[:, 1], color="0.8", linewidth=2, zorder=1)
        axes.set_title(subtitle)
        axes.set_aspect("equal", adjustable="datalim")
        axes.set_xlabel("x (m)")
        axes.grid(alpha=0.3)
    by_reason.set_ylabel("y (m)")
    for reason, colour in REASON_COLOURS.items():
        rows = reasons == reason
        if rows.any():
            by_reason.scatter(keyframes[rows, 0], keyframes[rows, 1], s=18, color=colour, label=f"{reason} ({rows.sum()})",
                              zorder=2)
    for name in sorted(set(scene_classes.tolist()), key=lambda c: (c == "undefined", c)):
        rows = scene_classes == name
        by_class.scatter(keyframes[rows, 0], keyframes[rows, 1], s=18, color=colours.get(name, "black"),
                         label=f"{name or 'unclassified'} ({rows.sum()})", zorder=2)
    for axes in (by_reason, by_class):
        if axes.collections:
            axes.legend(fontsize="small", loc="best")
    figure.suptitle(title)
    figure.savefig(path)


def confusion(matrix: np.ndarray, classes: Sequence[str], path: Path, title: str) -> None:
    """Row-normalised confusion matrix with the counts written in each cell."""
    figure = _figure(1.2 * len(classes) + 3.0, 1.0 * len(classes) + 2.2)
    axes = figure.subplots()
    totals = matrix.sum(axis=1, keepdims=True)
    share = np.divide(matrix, totals, out=np.zeros(matrix.shape, dtype=float), where=totals > 0)
    image = axes.imshow(share, cmap="Blues", vmin=0.0, vmax=1.0)
    for (i, j), count in np.ndenumerate(matrix):
        axes.text(j, i, str(count), ha="center", va="center", color="white" if share[i, j] > 0.5 else "black")
    axes.set_xticks(range(len(classes)), labels=list(classes), rotation=35, ha="right")
    axes.set_yticks(range(len(classes)), labels=list(classes))
    axes.set_xlabel("predicted")
    axes.set_ylabel("ground truth")
    axes.set_title(title)
    figure.colorbar(image, ax=axes, fraction=0.046, label="share of the true class")
    figure.savefig(path)


def thumbnail_strip(images: Sequence[np.ndarray], path: Path, height: int = 72, gap: int = 2) -> None:
    """Images side by side at one height (RGB), as a PNG, written losslessly with OpenCV."""
    if not images:
        raise ValueError("no images for a thumbnail strip")
    tiles = []
    for image in images:
        rgb = np.asarray(image, dtype=np.uint8)
        if rgb.ndim == 2:
            rgb = np.repeat(rgb[:, :, None], 3, axis=2)
        width = max(1, round(rgb.shape[1] * height / rgb.shape[0]))
        tiles.append(cv2.resize(rgb[:, :, :3], (width, height), interpolation=cv2.INTER_AREA))
        tiles.append(np.full((height, gap, 3), 255, np.uint8))
    strip = np.concatenate(tiles[:-1], axis=1)
    if not cv2.imwrite(str(path), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")


def calibration_cdf(distances: Mapping[str, Sequence[float]], path: Path, title: str) -> None:
    """Calibration of a 2-D position covariance: per set of poses, the share whose Mahalanobis
    distance (the error in σ of its published ellipse) lies within d, against what a calibrated
    2-D Gaussian gives (d² is chi-square with 2 degrees of freedom: 1 - exp(-d²/2)). A curve above
    the reference is a covariance too wide for its error, below it too narrow."""
    figure = _figure(6.4, 4.4)
    axes = figure.subplots()
    grid = np.linspace(0.0, 5.0, 501)
    axes.plot(grid, 100.0 * (1.0 - np.exp(-0.5 * grid**2)), color="black", linestyle="--", label="chi-square(2)")
    for label, values in distances.items():
        ordered = np.sort(np.asarray(values, dtype=float))  # an infinite distance is never within
        if ordered.size == 0:
            continue
        share = 100.0 * np.searchsorted(ordered, grid, side="right") / ordered.size
        axes.plot(grid, share, label=f"{label} ({ordered.size})")
    for k in (1, 2, 3):
        axes.axvline(k, color="0.7", linewidth=0.8)
    axes.set_xlabel("Mahalanobis distance of the error (σ)")
    axes.set_ylabel("poses within it (%)")
    axes.set_xlim(0.0, 5.0)
    axes.set_ylim(0.0, 101.0)
    axes.set_title(title)
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small", loc="lower right")
    figure.savefig(path)
