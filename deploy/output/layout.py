"""The recordings' default layout (a Rerun blueprint), apart from the recorder: the emulator adds
the network plot to it without importing what recording needs (deploy/output/net.py)."""

from __future__ import annotations

import os
from collections.abc import Sequence

os.environ.setdefault("RERUN_ANALYTICS", "0")
import rerun.blueprint as rrb  # noqa: E402


def blueprint(l_max: float = 1.0, hosts: Sequence[str] = ()) -> rrb.Blueprint:
    """The default layout: the map big on the left; beside it the headline, average latency on a
    fixed 0..l_max axis, above tabs of one plot per quantity (and per-host network bytes, for an
    emulated run on `hosts`)."""
    tabs = [
        rrb.TimeSeriesView(
            name="belief error (cells)",
            origin="/metrics",
            contents=["/metrics/belief_error", "/metrics/uav_belief_error"],
        ),
        rrb.TimeSeriesView(name="radio (messages per tick)", origin="/metrics/radio"),
        rrb.TimeSeriesView(name="planning time (ms)", origin="/metrics/planning"),
    ]
    if hosts:
        tabs.append(rrb.TimeSeriesView(name="network (bytes per tick)", origin="/metrics/net"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(
                name="map",
                origin="/",
                contents=["/world/**", "/ugv/**", "/uav/**", "/comms/**"],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(
                    name="average latency",
                    origin="/metrics/avg_latency",
                    axis_y=rrb.ScalarAxis(range=(0.0, l_max), zoom_lock=True),
                ),
                rrb.Tabs(*tabs, name="per quantity"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )
