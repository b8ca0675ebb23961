"""Pictures of a monitoring state in the style of the paper's Fig. 2 (matplotlib, Agg, no pyplot)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PatchCollection
from matplotlib.colors import LinearSegmentedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from deploy.scenario.config import Scenario
from deploy.scenario.ground import build_map, start_positions
from world.fov import fov_bounds
from world.visibility import visible_mask

# Pure green is latency 0, pure black is l_max (paper, Fig. 2); obstacles are red.
LATENCY_CMAP = LinearSegmentedColormap.from_list("latency", ["#00ff00", "#000000"]).with_extremes(
    bad="#e41a1c"
)
UGV_COLOR = "#1f4fff"
PATH_COLOR = "#9b30ff"
UAV_COLOR = "#00e5ff"
DPI = 150


def render_state(
    occupancy: np.ndarray,
    latency: np.ndarray,
    l_max: float,
    ugv_positions: np.ndarray,
    vis_range: float,
    uav_position: tuple[int, int] | None = None,
    fov: int | None = None,
    paths: Sequence[np.ndarray] | None = None,
    title: str | None = None,
) -> Figure:
    """Draw latency, obstacles, UGVs with their visibility circles, planned paths and the UAV.

    Arrays are indexed [row, col]; cell (r, c) spans x in [c, c+1], y in [r, r+1] with row 0 at
    the top, so a robot on (r, c) sits at (c + 0.5, r + 0.5). `paths` holds one (k, 2) array of
    cells per UGV (drawn from the first cell to the last, with an arrow head at the end).
    """
    occupancy = np.asarray(occupancy, dtype=bool)
    rows, cols = occupancy.shape
    fig = Figure(figsize=_figsize(rows, cols), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    _draw_latency(fig, ax, occupancy, latency, l_max)
    if paths is not None:
        _draw_paths(ax, paths)
    _draw_ugvs(ax, np.asarray(ugv_positions).reshape(-1, 2), vis_range, rows, cols)
    if uav_position is not None:
        _draw_uav(ax, uav_position, fov, occupancy.shape)
    ax.set_xlim(0, cols)
    ax.set_ylim(rows, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("col")
    ax.set_ylabel("row")
    if title is not None:
        ax.set_title(title)
    return fig


def _figsize(rows: int, cols: int) -> tuple[float, float]:
    # Map side of about 7 inches, plus room for the colour bar and the labels.
    scale = 7.0 / max(rows, cols)
    return cols * scale + 1.6, rows * scale + 0.9


def _draw_latency(
    fig: Figure, ax, occupancy: np.ndarray, latency: np.ndarray, l_max: float
) -> None:
    shown = np.ma.masked_array(np.asarray(latency, dtype=float), mask=occupancy)
    image = ax.imshow(
        shown,
        cmap=LATENCY_CMAP,
        vmin=0.0,
        vmax=l_max,
        origin="upper",
        extent=(0, occupancy.shape[1], occupancy.shape[0], 0),
        interpolation="nearest",
    )
    fig.colorbar(image, ax=ax, label="latency (obstacles red)", shrink=0.8)


def _draw_ugvs(ax, positions: np.ndarray, vis_range: float, rows: int, cols: int) -> None:
    centres = positions[:, ::-1] + 0.5
    body = max(0.6, max(rows, cols) / 80)
    ax.add_collection(
        PatchCollection(
            [Circle(tuple(p), vis_range) for p in centres],
            facecolor="none",
            edgecolor="black",
            linewidth=0.8,
        )
    )
    ax.add_collection(
        PatchCollection(
            [Circle(tuple(p), body) for p in centres],
            facecolor=UGV_COLOR,
            edgecolor="white",
            linewidth=0.6,
            zorder=4,
        )
    )


def _draw_paths(ax, paths: Sequence[np.ndarray]) -> None:
    for path in paths:
        xy = np.asarray(path, dtype=float).reshape(-1, 2)[:, ::-1] + 0.5
        if len(xy) < 2:
            continue
        ax.plot(xy[:, 0], xy[:, 1], color=PATH_COLOR, linewidth=1.4, zorder=3)
        ax.annotate(
            "",
            xy=tuple(xy[-1]),
            xytext=tuple(xy[-2]),
            arrowprops={"arrowstyle": "-|>", "color": PATH_COLOR, "lw": 1.4, "mutation_scale": 14},
            zorder=3,
        )


def _draw_uav(ax, position: tuple[int, int], fov: int | None, shape: tuple[int, int]) -> None:
    r, c = position
    if fov is not None:
        r0, r1, c0, c1 = fov_bounds((r, c), fov, shape)
        box = Rectangle((c0, r0), c1 - c0, r1 - r0, fill=False, edgecolor=UAV_COLOR, linewidth=1.6)
        box.set_linestyle((0, (4, 2)))
        ax.add_patch(box)
    ax.plot(
        c + 0.5,
        r + 0.5,
        marker="X",
        markersize=11,
        color=UAV_COLOR,
        markeredgecolor="black",
        zorder=5,
    )


def render_scenario(sc: Scenario, out_path: str | Path) -> Path:
    """Save a PNG of the scenario at its start: latency at `initial`, then zero where UGVs see."""
    occupancy = build_map(sc)
    ugvs, uav = start_positions(sc, occupancy)
    latency = np.full(occupancy.shape, sc.latency.initial_latency)
    for p in ugvs:
        latency[visible_mask(occupancy, (int(p[0]), int(p[1])), sc.ugv.vis_range)] = 0.0
    uav_text = "" if uav is None else f", UAV at {uav}"
    fig = render_state(
        occupancy,
        latency,
        sc.latency.l_max,
        ugvs,
        sc.ugv.vis_range,
        uav_position=uav,
        fov=sc.uav.fov if uav is not None else None,
        title=f"{sc.name}: {len(ugvs)} UGVs after their first look{uav_text} (seed {sc.seed})",
    )
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI)
    return out
