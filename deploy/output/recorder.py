"""Records a run into a Rerun `.rrd` (layout: docs/design.md, Recording layout). The runners (the
coordinator, the in-process loop) reach Rerun only through this module; it takes reports and
telemetry and logs them, nothing more. The default blueprint is in deploy/output/layout.py."""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa

from agents.base import UAV_NAME, ugv_index
from agents.uav.heatmap import weight_heatmap
from comms.messages import Telemetry, TickReport

os.environ.setdefault("RERUN_ANALYTICS", "0")
import rerun as rr  # noqa: E402  (after the analytics opt-out)

from deploy.output.layout import blueprint  # noqa: E402

log = logging.getLogger(__name__)

UGV_COLOUR = (40, 90, 255)
UAV_COLOUR = (255, 200, 0)
PLAN_COLOUR = (160, 60, 200)
BELIEF_COLOUR = (255, 0, 255)
PARTICLE_COLOUR = (255, 140, 0)
LINK_COLOUR = (255, 255, 255)
# Every series (under metrics/) and its legend, with its unit. Radio counts are per tick (the
# report's totals since the start, differenced), so one busy tick cannot flatten the others.
RADIO = ("sent", "delivered", "dropped_range", "dropped_other")
METRIC_LABELS = (  # (series, legend, colour): plots that share a view get distinct colours
    ("avg_latency", "average latency (0 to l_max)", (30, 160, 60)),
    ("belief_error", "UGVs' position belief error (cells)", UGV_COLOUR),
    ("uav_belief_error", "UAV's position belief error (cells)", UAV_COLOUR),
    ("radio/sent", "radio messages sent (per tick)", (120, 120, 120)),
    ("radio/delivered", "radio messages delivered (per tick)", (30, 160, 60)),
    # Out of range: beyond the disk, or under the log-distance models the link budget not met.
    ("radio/dropped_range", "radio messages dropped, out of range (per tick)", (220, 50, 50)),
    ("radio/dropped_other", "radio messages dropped, other (per tick)", (160, 60, 200)),
    ("planning/max_ms", "planning time, max over agents (ms)", (220, 50, 50)),
    ("planning/mean_ms", "planning time, mean over agents (ms)", (40, 90, 255)),
)
TRAIL_TICKS = 50  # the default of record.trail_ticks
# What changes from tick to tick is kept here and sent as columns, one send_columns per entity,
# every BATCH ticks (and at every flush, rotate and close): one rr.log per entity and tick was most
# of the recorder's cost (177 of them a tick at 40 UGVs, each about 0.1-0.15 ms in Rerun's
# Python). With a live viewer the rows are also sent every LIVE_S seconds, so that its views are
# at most that far behind. The two images go so too up to IMAGE_COLUMN_BYTES, their format
# logged once, static: an rr.Image a tick cost about 0.3 ms each whatever its size, half the
# recorder's time at 50x50. A larger one is logged as it comes: at 250x250 its bytes are the
# cost, and batching them took more time, not less (docs/performance-log.md, An eleventh pass).
BATCH = 64
LIVE_S = 0.5
BATCH_BYTES = 16 << 20  # and whenever the rows kept reach this much (a team with large beliefs)
IMAGE_COLUMN_BYTES = 64 << 10  # (an RGB image of up to about 147x147)
IMAGES = {"world/latency": (3, -1.0), "uav/heatmap": (4, -0.5)}  # entity: (channels, draw order)
CLOSE_FLUSH_S = 10.0  # how long closing waits for the sinks to take what was logged


def latency_image(latency_q: np.ndarray, occupancy: np.ndarray) -> np.ndarray:
    """RGB: free cells pure green at latency 0 to black at l_max, obstacles red (paper Fig. 2)."""
    img = np.zeros((*latency_q.shape, 3), dtype=np.uint8)
    img[..., 1] = 255 - latency_q
    img[occupancy] = (200, 30, 30)
    return img


def heatmap_image(
    particles: np.ndarray, weights: np.ndarray, cell: int, shape: tuple[int, int]
) -> np.ndarray:
    """RGBA at map resolution of the sums of particle weights per coarse `cell` x `cell` square
    (each of robot r's particles carries W_r); alpha up to 160 at the hottest square, 0 at none."""
    rows, cols = shape
    coarse = weight_heatmap(particles, weights, shape, cell)
    top = coarse.max()
    level = coarse / top if top > 0 else coarse
    # Each square's alpha, then the squares spread to the map's cells (in bytes: spreading the
    # floats first and rounding every cell gave the same bytes, and took 0.7 ms at 250x250).
    alpha = np.round(160 * level).astype(np.uint8)
    img = np.zeros((rows, cols, 4), dtype=np.uint8)
    img[..., 0], img[..., 1] = 255, 120
    img[..., 3] = alpha.repeat(cell, axis=0).repeat(cell, axis=1)[:rows, :cols]
    return img


def _centre(cells: np.ndarray) -> np.ndarray:
    """(row, col) cells to Rerun 2D points (x, y) at the cell centres."""
    cells = np.asarray(cells, dtype=np.float32).reshape(-1, 2)
    return cells[:, ::-1] + 0.5


# How the rows kept of each kind of entity become its columns, a row per tick.
def _points(rows: list[np.ndarray]):
    return rr.Points2D.columns(positions=np.concatenate(rows)).partition([len(r) for r in rows])


# Rerun's type for a batch of line strips. Strips of unequal lengths handed to Rerun as arrays
# are converted one by one in its Python (about 10 us each: the trails, a strip a robot and
# tick, were a sixth of a coordinator's time at paper-ugv); built here in one go, as Arrow.
_STRIPS = rr.components.LineStrip2DBatch([]).as_arrow_array().type


def _strip_array(strips: list[np.ndarray]) -> pa.Array:
    """The Arrow array of `strips` ((k, 2) arrays of points), as Rerun would make it."""
    offsets = np.zeros(len(strips) + 1, dtype=np.int32)
    np.cumsum([len(strip) for strip in strips], out=offsets[1:])
    flat = np.concatenate(strips).astype(np.float32).reshape(-1) if strips else np.zeros(0)
    points = pa.FixedSizeListArray.from_arrays(
        pa.array(flat, pa.float32()), type=_STRIPS.value_type
    )
    return pa.ListArray.from_arrays(pa.array(offsets), points, type=_STRIPS)


def _strips(rows: list[np.ndarray]):  # one strip a row
    return rr.LineStrips2D.columns(strips=_strip_array(rows))


def _strip_sets(rows: list[list[np.ndarray]]):  # any number of strips a row
    strips = [strip for row in rows for strip in row]
    return rr.LineStrips2D.columns(strips=_strip_array(strips)).partition([len(r) for r in rows])


def _ellipse_centres(rows: list[np.ndarray]):
    return rr.Ellipses2D.columns(centers=np.concatenate(rows))


def _box_centres(rows: list[np.ndarray]):
    return rr.Boxes2D.columns(centers=np.concatenate(rows))


def _scalars(rows: list[float]):
    return rr.Scalars.columns(scalars=rows)


def _image_buffers(rows: list[np.ndarray]):  # (the format is static: Recorder._log_static)
    return rr.Image.columns(buffer=np.stack(rows).reshape(len(rows), -1))


def belief_error(t: Telemetry, truth: np.ndarray) -> float:
    """Mean distance, in cells, from an agent's particles to the true positions of the robots
    they track (its own row excluded); -1 when it keeps no position belief."""
    if t.belief_error >= 0:
        return t.belief_error
    if t.particles.ndim != 3 or len(t.particles) != len(truth) or t.particles.size == 0:
        return -1.0
    d = np.linalg.norm(t.particles - truth[:, None, :], axis=2).mean(axis=1)
    own = ugv_index(t.agent)
    keep = np.arange(len(truth)) != (-1 if own is None else own)
    return float(d[keep].mean()) if keep.any() else -1.0


def belief_errors(group: Sequence[Telemetry], truth: np.ndarray) -> list[float]:
    """`belief_error` of each of `group`, in order, with the particle sets of one shape worked out
    in one pass (one call per agent took 1.8 ms a tick at 40 UGVs, this 0.47 ms). The same bits:
    each number is reduced along an axis of the same length, in the same order, either way."""
    out = [-1.0] * len(group)
    alike: dict[tuple, list[tuple[int, int]]] = {}  # (shape, tracks itself) -> (member, own row)
    for i, t in enumerate(group):
        own = ugv_index(t.agent)
        if t.belief_error >= 0 or t.particles.ndim != 3 or len(t.particles) != len(truth):
            out[i] = belief_error(t, truth)
        elif t.particles.size:  # (a UGV beyond the team has no row of its own to leave out)
            tracks_itself = own is not None and own < len(truth)
            alike.setdefault((t.particles.shape, tracks_itself), []).append((i, own))
    for (_, tracks_itself), members in alike.items():
        if tracks_itself and len(truth) == 1:
            continue  # a lone UGV tracks nobody else
        particles = np.stack([group[i].particles for i, _ in members])
        # norm's own sum of two squares, in floats as norm takes them (int32 squares overflow)
        offset = (particles - truth[None, :, None, :]).astype(np.float64)
        d = np.sqrt(np.square(offset[..., 0]) + np.square(offset[..., 1]))
        d = d.mean(axis=2)
        if tracks_itself:  # each one's own row left out
            keep = np.ones(d.shape, dtype=bool)
            keep[np.arange(len(members)), [own for _, own in members]] = False
            d = d[keep].reshape(len(members), -1)
        for (i, _), error in zip(members, d.mean(axis=1).tolist(), strict=True):
            out[i] = error
    return out


class _Trail:
    """The last `length` cells a robot stood on (centres, float32), oldest first: a window
    sliding along a buffer twice as long, moved back to its start once it reaches the end."""

    def __init__(self, length: int, points: np.ndarray | None = None) -> None:
        self.length = length
        self._buf = np.empty((2 * length, 2), dtype=np.float32)
        self._start = self._end = 0
        if points is not None and length:  # (a recorder without trails keeps none)
            for point in points[-length:]:
                self.append(point)

    def __len__(self) -> int:
        return self._end - self._start

    def append(self, point: np.ndarray) -> None:
        if self._end == len(self._buf):
            kept = self._end - self._start
            self._buf[:kept] = self._buf[self._start : self._end]
            self._start, self._end = 0, kept
        self._buf[self._end] = point
        self._end += 1
        self._start = max(self._start, self._end - self.length)

    def points(self) -> np.ndarray:
        """(len, 2): a copy, oldest first."""
        return self._buf[self._start : self._end].copy()


class Recorder:
    def __init__(
        self,
        path: str | Path,
        run_id: str,
        occupancy: np.ndarray,
        names: Sequence[str],
        vis_range: float,
        fov: int | None,
        heatmap_cell: int = 10,
        l_max: float = 1.0,
        trail_ticks: int = TRAIL_TICKS,
        live: str | None = None,
    ) -> None:
        """`l_max` fixes the latency plot's axis; `trail_ticks` is how many of its last cells
        a robot's trail shows (0: no trails); `live` is a viewer's gRPC URL
        (`rerun+http://HOST:PORT/proxy`) that gets everything the file gets, as it is logged."""
        self.path = Path(path)
        self.live = live
        self.trail_ticks = trail_ticks
        self.occupancy = occupancy
        self.names = list(names)
        self.vis_range = vis_range
        self.fov = fov
        self.heatmap_cell = heatmap_cell
        self.run_id = run_id
        self._trails: dict[str, _Trail] = {}
        self._last: dict[str, bytes] = {}  # a digest of what each entity showed when last logged
        self._radio: list[int] | None = None  # the radio totals of the last report logged
        # Not yet sent, per entity: how to make its columns, then the ticks and each one's row.
        self._rows: dict[str, tuple[Callable[[list], object], list[int], list]] = {}
        self._tick = 0  # the tick being logged
        self._batched = 0  # ticks logged since the rows were last sent, their bytes, and when
        self._kept_bytes = 0
        self._sent_at = time.monotonic()
        self.rec = rr.RecordingStream("vpm", recording_id=run_id)
        self._sink(self.path)
        self.rec.send_blueprint(blueprint(l_max))
        self._log_static()

    def rotate(self, path: str | Path) -> None:
        """Finish this file and go on in a new one at `path`, under the same recording id (a
        segment: deploy.output.segments). The map and the styles are logged again, so each file
        stands on its own; what was last shown is remembered across, so nothing is logged twice.

        The same stream is pointed at the new file (the old one is complete when this returns):
        a new RecordingStream per segment kept about 3 MB of the last one alive, each time."""
        self.flush()
        self.path = Path(path)
        self._sink(self.path)
        self._log_static()

    def _sink(self, path: Path) -> None:
        """Write to the file at `path` (and stream to the live viewer, if any)."""
        if self.live is None:
            self.rec.save(str(path))
        else:
            self.rec.set_sinks(rr.FileSink(str(path)), rr.GrpcSink(self.live))

    def state(self) -> dict:
        """What the recording of the next tick depends on from the ticks before it: what each
        entity last showed (as a digest: an entity unchanged is not logged again) and each
        robot's trail. A coordinator keeps it with each segment it seals (`follow`)."""
        return {
            "last": dict(self._last),
            "trails": {e: t.points().tobytes() for e, t in self._trails.items()},
        }

    def follow(self, report: TickReport | None, state: dict | None = None) -> None:
        """Go on after `report`, recorded before (by a coordinator that was restarted), as if
        this recorder had recorded every tick up to it: the per-tick radio counts are
        differences from its totals, and `state` (that of `state()` then) says what was shown."""
        if report is not None:
            self._radio = [getattr(report, what) for what in RADIO]
        if state is not None:
            self._last = dict(state["last"])
            self._trails = {
                e: _Trail(self.trail_ticks, np.frombuffer(b, dtype=np.float32).reshape(-1, 2))
                for e, b in state["trails"].items()
            }

    def flush(self) -> None:
        """Wait until everything logged is in the file."""
        self._send_rows()
        self.rec.flush()

    def keep_up(self) -> None:
        """Wait until Rerun's threads have written what was sent to them. What is batched here
        (at most BATCH ticks) stays batched, unless a live viewer has waited LIVE_S for it: a
        run that stalls (a world gone, telemetry waited for) still shows its last ticks."""
        if self._late():
            self._send_rows()
        self.rec.flush()

    def _later(self, entity: str, columns: Callable[[list], object], row) -> None:
        """Keep `row`, what `entity` shows at this tick, until the rows are sent as columns."""
        ticks, rows = self._rows.setdefault(entity, (columns, [], []))[1:]
        ticks.append(self._tick)
        rows.append(row)
        if isinstance(row, np.ndarray):
            self._kept_bytes += row.nbytes
        elif isinstance(row, list):  # a row of strips
            self._kept_bytes += sum(strip.nbytes for strip in row)
        else:  # a scalar
            self._kept_bytes += 8

    def _image(self, entity: str, pixels: np.ndarray) -> None:
        """What image `entity` shows at this tick: kept as a row, or logged at once if it is
        larger than IMAGE_COLUMN_BYTES."""
        if pixels.nbytes <= IMAGE_COLUMN_BYTES:
            self._later(entity, _image_buffers, pixels)
        else:
            self.rec.log(entity, rr.Image(pixels, draw_order=IMAGES[entity][1]))

    def _send(self, entity: str) -> None:
        columns, ticks, rows = self._rows.get(entity, (None, [], []))
        if ticks:
            self.rec.send_columns(
                entity, indexes=[rr.TimeColumn("tick", sequence=ticks)], columns=columns(rows)
            )
            ticks.clear()
            rows.clear()

    def _send_rows(self) -> None:
        """Send every entity's rows kept since the last time, as its columns."""
        for entity in self._rows:
            self._send(entity)
        self._batched = 0
        self._kept_bytes = 0
        self._sent_at = time.monotonic()

    @classmethod
    def for_scenario(
        cls, path: str | Path, run_id: str, sc, occupancy: np.ndarray, names, live=None
    ):
        """The recorder of a run of scenario `sc` (both runners build it the same way)."""
        uav = sc.uav if sc.uav.enabled else None
        return cls(
            path,
            run_id,
            occupancy,
            names,
            sc.ugv.vis_range,
            uav.fov if uav else None,
            uav.heatmap_cell if uav else 10,
            l_max=sc.latency.l_max,
            trail_ticks=sc.record.trail_ticks,
            live=live,
        )

    def _styles(self) -> list[tuple[str, object]]:
        """(entity, archetype with its styling only) of every entity a tick may show."""
        styles: list[tuple[str, object]] = [
            (f"metrics/{name}", rr.SeriesLines(names=label, colors=colour))
            for name, label, colour in METRIC_LABELS
        ]
        for index in (i for i in map(ugv_index, self.names) if i is not None):
            base = f"ugv/{index}"
            ring = [[self.vis_range, self.vis_range]]
            styles += [
                (base, rr.Points2D.from_fields(radii=0.6, colors=UGV_COLOUR, labels=[str(index)])),
                (f"{base}/trail", rr.LineStrips2D.from_fields(colors=UGV_COLOUR, radii=0.12)),
                (f"{base}/vision", rr.Ellipses2D.from_fields(half_sizes=ring, colors=(0, 0, 0),
                                                             line_radii=0.08)),
                (f"{base}/plan", rr.LineStrips2D.from_fields(colors=PLAN_COLOUR, radii=0.15)),
                (f"{base}/belief", rr.Points2D.from_fields(radii=0.25, colors=BELIEF_COLOUR)),
            ]  # fmt: skip
        styles += [
            ("uav", rr.Points2D.from_fields(radii=0.9, colors=UAV_COLOUR)),
            ("uav/trail", rr.LineStrips2D.from_fields(colors=UAV_COLOUR, radii=0.2)),
            ("uav/particles", rr.Points2D.from_fields(radii=0.3, colors=PARTICLE_COLOUR)),
            ("comms/links", rr.LineStrips2D.from_fields(colors=LINK_COLOUR, radii=0.1)),
        ]
        if self.fov:
            half = [[self.fov / 2, self.fov / 2]]
            styles.append(("uav/fov", rr.Boxes2D.from_fields(half_sizes=half, colors=UAV_COLOUR)))
        return styles

    def _log_static(self) -> None:
        """The map, and every entity's styling once: per tick only positions change (logging
        colours and radii every tick cost most of the recorder's time)."""
        occ = np.where(self.occupancy, 255, 0).astype(np.uint8)
        self.rec.log("world/occupancy", rr.Image(occ, draw_order=-2.0), static=True)
        rows, cols = self.occupancy.shape
        for entity, (channels, order) in IMAGES.items():
            if entity.startswith("uav") and UAV_NAME not in self.names:
                continue
            if rows * cols * channels <= IMAGE_COLUMN_BYTES:  # sent as columns: see _image
                model = {3: "RGB", 4: "RGBA"}[channels]
                shape = rr.components.ImageFormat(
                    width=cols, height=rows, color_model=model, channel_datatype="U8"
                )
                image = rr.Image.from_fields(format=shape, draw_order=order)
                self.rec.log(entity, image, static=True)
        for entity, archetype in self._styles():
            self.rec.log(entity, archetype, static=True)

    def log_tick(self, report: TickReport, telemetry: Sequence[Telemetry] = ()) -> None:
        rec = self.rec
        self._tick = report.tick
        rec.set_time("tick", sequence=report.tick)
        self._image("world/latency", latency_image(report.latency_q, self.occupancy))
        for i, pos in enumerate(report.ugv_positions):
            self._log_ugv(i, pos)
        if report.uav_position is not None:
            self._log_uav(report.uav_position)
        if report.links:
            where = {n: p for n, p in self._positions(report).items()}
            strips = [
                _centre(np.array([where[a], where[b]]))
                for a, b in report.links
                if a in where and b in where
            ]
            if self._changed("comms/links", np.array(strips, dtype=np.float32)):
                self._later("comms/links", _strip_sets, strips)
        elif self._changed("comms/links", np.zeros(0)):
            self._send("comms/links")  # what it showed before, then the clear
            rec.log("comms/links", rr.Clear(recursive=False))
        self._scalar("metrics/avg_latency", report.avg_latency)
        totals = [getattr(report, what) for what in RADIO]
        before = self._radio if self._radio is not None else [0] * len(RADIO)
        for what, now, then in zip(RADIO, totals, before, strict=True):
            self._scalar(f"metrics/radio/{what}", now - then)
        self._radio = totals
        plan = [t.plan_s for t in telemetry]
        if plan:
            self._scalar("metrics/planning/max_ms", 1e3 * max(plan))
            self._scalar("metrics/planning/mean_ms", 1e3 * sum(plan) / len(plan))
        for key, group in (
            ("belief_error", [t for t in telemetry if ugv_index(t.agent) is not None]),
            ("uav_belief_error", [t for t in telemetry if t.agent == UAV_NAME]),
        ):
            errors = [e for e in belief_errors(group, report.ugv_positions) if e >= 0]
            if errors:
                self._scalar(f"metrics/{key}", float(np.mean(errors)))
        for t in telemetry:
            self._log_telemetry(t)
        self._batched += 1
        if self._batched >= BATCH or self._kept_bytes >= BATCH_BYTES or self._late():
            self._send_rows()

    def _late(self) -> bool:
        """Whether a live viewer has waited LIVE_S for the rows kept."""
        return self.live is not None and time.monotonic() - self._sent_at > LIVE_S

    def _scalar(self, entity: str, value: float) -> None:
        self._later(entity, _scalars, value)

    def _changed(self, entity: str, data: np.ndarray) -> bool:
        """Whether `data` differs from what `entity` last showed (and remember it). Rerun shows
        the latest value logged, so logging an unchanged one again only costs time: most robots
        hold still, or keep their plan and particles, on most ticks."""
        key = hashlib.blake2b(np.ascontiguousarray(data), digest_size=16).digest()
        if self._last.get(entity) == key:
            return False
        self._last[entity] = key
        return True

    def _positions(self, report: TickReport) -> dict[str, tuple[int, int]]:
        out = {f"ugv-{i}": tuple(p) for i, p in enumerate(report.ugv_positions)}
        if report.uav_position is not None:
            out["uav"] = report.uav_position
        return out

    def _log_trail(self, entity: str, centre: np.ndarray) -> None:
        if not self.trail_ticks:
            return
        trail = self._trails.get(entity)
        if trail is None:
            trail = self._trails[entity] = _Trail(self.trail_ticks)
        trail.append(centre[0])
        self._later(f"{entity}/trail", _strips, trail.points())

    def _log_ugv(self, i: int, pos: np.ndarray) -> None:
        centre = _centre(pos)
        if not self._changed(f"ugv/{i}", centre):
            return
        self._later(f"ugv/{i}", _points, centre)
        self._log_trail(f"ugv/{i}", centre)
        self._later(f"ugv/{i}/vision", _ellipse_centres, centre)

    def _log_uav(self, pos: tuple[int, int]) -> None:
        centre = _centre(np.array(pos))
        if not self._changed("uav", centre):
            return
        self._later("uav", _points, centre)
        self._log_trail("uav", centre)
        if self.fov:
            half = self.fov // 2
            box = [[pos[1] - half + self.fov / 2, pos[0] - half + self.fov / 2]]
            self._later("uav/fov", _box_centres, np.array(box, dtype=np.float32))

    def _log_telemetry(self, t: Telemetry) -> None:
        index = ugv_index(t.agent)
        if index is not None:
            base = f"ugv/{index}"
            if len(t.path) and self._changed(f"{base}/plan", t.path):
                self._later(f"{base}/plan", _strips, _centre(t.path))
            if t.particles.size and self._changed(f"{base}/belief", t.particles):
                self._later(f"{base}/belief", _points, _centre(t.particles.reshape(-1, 2)))
        elif t.particles.size:
            if self._changed("uav/particles", t.particles):
                self._later("uav/particles", _points, _centre(t.particles.reshape(-1, 2)))
            if t.weights.shape == t.particles.shape[:1]:
                self._log_heatmap(t.particles, t.weights)

    def _log_heatmap(self, particles: np.ndarray, weights: np.ndarray) -> None:
        """The UAV's heatmap (docs/design.md, L-PF: per coarse cell, the latency weights of the
        particles in it), drawn over the map as translucent orange, brighter where hotter."""
        heat = heatmap_image(particles, weights, self.heatmap_cell, self.occupancy.shape)
        if self._changed("uav/heatmap", heat):
            self._image("uav/heatmap", heat)

    def close(self) -> None:
        self.flush()
        # Wait until what was logged is in the files and with the viewer: the coordinator ends
        # without the interpreter's teardown (deploy.runtime.child.exit_now). A viewer that is
        # gone is not waited for long.
        try:
            self.rec.flush(timeout_sec=CLOSE_FLUSH_S)
        except Exception as e:  # rerun raises on the timeout
            log.warning("the recording was not flushed within %g s: %s", CLOSE_FLUSH_S, e)
        self.rec.disconnect()
