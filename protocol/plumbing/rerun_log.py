"""The Rerun loggers every process calls, over the recording contract of protocol.recording.

One run is one Rerun recording: application id ``"corral"``, recording id = the
run id. Each process (sim server, every follower, or the in-process engine)
writes its own part file with :func:`open_recording`; :func:`merge_recordings`
joins the parts into one ``.rrd`` (``rerun OUT/recording.rrd`` opens it).

Logging only reads its inputs, never the control state, so it cannot change a
trajectory. It is decimated and batched: ``step()`` keeps every
``control_rate / log_rate``-th sample (default: the scenario's
``run.record_rate_hz``, the samples of ``timeseries.npz``), buffers it, and
every ``batch`` kept samples sends each entity's buffer as one
``send_columns`` call. A ``step()`` that keeps nothing returns at once.

Entity paths and timelines: protocol.recording.
"""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
from itertools import combinations
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from protocol.recording import (APP_ID, BLACK, BLUE, FOLLOWER_LEAVES, GREY, RED, SIM_TIME, STEP, Paths, follower_colour,
                                part_path)

__all__ = ["open_recording", "close_recording", "merge_recordings", "recording_stats", "rerun_binary", "blueprint",
           "tab_names", "world_contents", "edge_consensus", "WorldLogger", "FollowerLogger", "RunLogger", "log_timeseries", "DEFAULT_BATCH"]

DEFAULT_BATCH = 100
"""Kept samples per ``send_columns`` batch (1 s of simulated time at the default 100 Hz)."""


def open_recording(run_id: str, role: str, path: Path | None, send_properties: bool = True,
                   url: str | None = None) -> rr.RecordingStream:
    """A stream of recording ``run_id`` (application ``corral``), saved to a file and/or streamed.

    ``path``: the ``.rrd`` file, or a run folder (then :func:`part_path` (folder, role)), or None
    (no file). ``url``: a viewer's gRPC address (``rerun+http://127.0.0.1:9876/proxy``), or None.
    Not the global stream: several may coexist in one process. Every process of a run uses the
    same ``run_id``; only one (the world) should ``send_properties``, or the merged file has duplicates.
    """
    rec = rr.RecordingStream(APP_ID, recording_id=run_id, send_properties=send_properties)
    sinks = []
    if path is not None:
        path = Path(path)
        if path.suffix != ".rrd":
            path = part_path(path, role)
        path.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(path)))
    if url is not None:
        sinks.append(rr.GrpcSink(url))
    if sinks:
        rec.set_sinks(*sinks)
    if send_properties:
        rec.send_recording_name(f"corral {run_id}")
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Flush and close the file sink (writes the footer): the part can be merged after this."""
    rec.flush()
    rec.disconnect()


def rerun_binary() -> Path:
    """The ``rerun`` CLI shipped in the rerun-sdk wheel (not looked up on PATH)."""
    with contextlib.suppress(ImportError):
        import rerun_cli

        exe = Path(rerun_cli.__file__).resolve().parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if exe.is_file():
            return exe
    exe = Path(sys.executable).parent / "rerun"  # the wheel's launcher script
    if exe.is_file():
        return exe
    raise FileNotFoundError("rerun CLI not found in the rerun-sdk package nor next to " + sys.executable)


def merge_recordings(parts: list[Path], out: Path) -> Path:
    """``rerun rrd optimize parts... -o out``: one .rrd holding every part's entities, compacted.

    Parts with the same recording id become one recording; Rerun's own compaction then joins
    each entity's many small batches (one per ``send_columns``) into few large chunks, so the file
    sits at the lower bound ``rerun rrd stats`` reports instead of ~20x above it. The CLI runs with
    ``CI=1``, under which it neither sends nor writes usage analytics (checked with rerun 0.41).
    """
    parts = [Path(p) for p in parts]
    missing = [str(p) for p in parts if not p.is_file()]
    if not parts or missing:
        raise FileNotFoundError(f"merge_recordings: missing part files: {', '.join(missing) or '(none given)'}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    res = _rerun_cli("rrd", "optimize", *map(str, parts), "-o", str(out))
    if res.returncode != 0 or not out.is_file():
        raise RuntimeError(f"rerun rrd optimize failed ({res.returncode}): {res.stderr.strip()[-2000:]}")
    return out


def _rerun_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(rerun_binary()), *args], env={**os.environ, "CI": "1"}, capture_output=True,
                          text=True, check=False)


def recording_stats(path: Path) -> str:
    """``rerun rrd stats path``: what the file holds, and its chunk count against the lower bound."""
    res = _rerun_cli("rrd", "stats", str(path))
    if res.returncode != 0:
        raise RuntimeError(f"rerun rrd stats failed ({res.returncode}): {res.stderr.strip()[-2000:]}")
    return res.stdout


# ---- blueprint ---------------------------------------------------------------------------
AXIS_MARGIN = 0.03
"""Past the run's end on a plot's time axis, as a fraction of the run: the last tick's label is not clipped."""


def _whole_run(duration_s: float) -> dict:
    """A time-series view's range over the whole run: it queries every sample of either timeline,
    and its x axis opens on [0, duration (1 + AXIS_MARGIN)] of sim_time (the viewer's default is a
    window of ~1,000 samples around the cursor)."""
    everything = [rrb.VisibleTimeRange(name, start=rrb.TimeRangeBoundary.infinite(),
                                       end=rrb.TimeRangeBoundary.infinite()) for name in (SIM_TIME, STEP)]
    axis = rrb.TimeAxis(view_range=rrb.TimeRange(
        start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
        end=rrb.TimeRangeBoundary.absolute(seconds=duration_s * (1.0 + AXIS_MARGIN))))
    return {"time_ranges": everything, "axis_x": axis}


def _eye(scenario) -> rrb.EyeControls3D:
    """The 3D eye follows the hull's centre (the formation moves over the whole leader path), from
    above one side at a distance of about two hull edges: close enough to read the followers' labels."""
    edge = 4.0 / math.sqrt(6.0) * scenario.hull_circumradius_m  # the edge of a regular tetrahedron that wide
    return rrb.EyeControls3D(tracking_entity=Paths.CENTRE, look_target=[0.0, 0.0, 0.0],
                             position=[1.1 * edge, -1.1 * edge, 0.8 * edge])


def world_contents(n_followers: int) -> list[str]:
    """The 3D view's entities, one by one (a ``*`` inside a path is no wildcard in a blueprint)."""
    world = [Paths.LEADERS, Paths.HULL, Paths.FOLLOWERS, Paths.DETECTION_RADIUS, Paths.TRAILS, Paths.CENTRE,
             Paths.CENTRE_TRAJECTORY]
    return world + [Paths.follower(i, leaf) for i in range(n_followers) for leaf in ("estimate", "funnel", "detections")]


def blueprint(scenario, *, active_tab: int | None = None) -> rrb.Blueprint:
    """The 3D world and the events beside time-series tabs grouped like the paper's Figs. 5-8.

    Every time-series view spans the run (:func:`_whole_run`), ``sim_time`` is the active
    timeline, and per-follower plots are titled ``f1`` .. ``fN`` under a tab naming the signal.
    ``active_tab``: the tab shown first (index into :func:`tab_names`; default the first).
    """
    n = scenario.team.followers
    events = rrb.TextLogView(
        name="Events", origin="/", contents=[Paths.EVENTS] + [Paths.follower(i, "events") for i in range(n)],
        columns=rrb.TextLogColumns(timeline_columns=[rrb.encodings.TimelineColumn(SIM_TIME),
                                                     rrb.encodings.TimelineColumn(STEP, visible=False)],
                                   text_log_columns=["LogLevel", "Body"]))
    world = rrb.Vertical(
        rrb.Spatial3DView(name="World (Fig. 4): hull, followers in d_r, estimates in their funnels", origin="/",
                          contents=world_contents(n),
                          eye_controls=_eye(scenario)),
        events, row_shares=[5, 2])
    return rrb.Blueprint(
        rrb.Horizontal(world, rrb.Tabs(*_tabs(scenario), active_tab=active_tab), column_shares=[3, 2]),
        rrb.TimePanel(timeline=SIM_TIME, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))


def _tabs(scenario) -> list:
    n, span = scenario.team.followers, _whole_run(scenario.run.duration_s)

    def series(name: str, **kw) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, **kw, **span)

    def per_follower(leaf: str, title: str) -> rrb.Grid:
        return rrb.Grid(*[series(f"f{i + 1}", origin=Paths.follower(i, leaf)) for i in range(n)], name=title)

    return [
        rrb.Vertical(series("Fig. 5: max_i |p_i - c| and the hull's inradius",
                            contents=[Paths.MAX_CENTRE_DISTANCE, Paths.INRADIUS]),
                     series("Fig. 7: minimum inter-agent distance and 2R", contents=[Paths.MIN_DISTANCE, Paths.TWO_R]),
                     name="Figs. 5, 7"),
        per_follower("distance", "Fig. 6: e^d in rho^d"),
        series("Fig. 8: |p_i^d - c|", contents=[Paths.ESTIMATE_DISTANCE, Paths.INRADIUS]),
        per_follower("velocity", "e^v in rho^v"),
        series("consensus ratio", contents=[Paths.follower(i, "consensus_ratio") for i in range(n)]),
        per_follower("consensus", "|e_ij| in rho_ij"),
        per_follower("command", "u"),
        per_follower("repulsion", "v_col"),
    ]


def tab_names(scenario) -> list[str]:
    """The blueprint's tabs in order (what ``active_tab`` indexes)."""
    return [str(t.name) for t in _tabs(scenario)]


# ---- column senders (one send_columns per entity and batch) -------------------------------
def _indexes(steps, times) -> list:
    """The two timelines of a batch, built once and shared by its entities. Seconds become whole
    nanoseconds by rounding (the SDK would truncate: 0.003 s -> 2999999 ns)."""
    ns = np.rint(np.asarray(times, dtype=np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")
    return [rr.TimeColumn(STEP, sequence=np.asarray(steps, dtype=np.int64)), rr.TimeColumn(SIM_TIME, duration=ns)]


def _send_scalars(rec, path: str, idx: list, values) -> None:
    """values (T,) or (T, W): W series on one entity."""
    v = np.asarray(values, dtype=np.float64)
    cols = rr.Scalars.columns(scalars=v.reshape(-1))
    if v.ndim == 2 and v.shape[1] != 1:
        cols = cols.partition([v.shape[1]] * v.shape[0])
    rec.send_columns(path, indexes=idx, columns=cols)


def _send_points(rec, path: str, idx: list, points) -> None:
    """points (T, K, 3), or a list of T arrays (K_j, 3) of varying K_j."""
    if isinstance(points, np.ndarray) and points.ndim == 3:
        lengths = [points.shape[1]] * points.shape[0]
        flat = points.reshape(-1, 3)
    else:
        arrs = [np.asarray(p, dtype=np.float32).reshape(-1, 3) for p in points]
        lengths = [len(a) for a in arrs]
        flat = np.concatenate(arrs) if arrs else np.zeros((0, 3), np.float32)
    cols = rr.Points3D.columns(positions=np.asarray(flat, dtype=np.float32)).partition(lengths)
    rec.send_columns(path, indexes=idx, columns=cols)


def _send_strips(rec, path: str, idx: list, strips, per_frame: list[int]) -> None:
    """strips: every frame's strips in turn, per_frame[j] of them for frame j; an (S, P, 3) array
    (strips of equal length) converts fastest."""
    cols = rr.LineStrips3D.columns(strips=strips).partition(per_frame)
    rec.send_columns(path, indexes=idx, columns=cols)


def _series_style(rec, path: str, names: list[str], colours: list) -> None:
    rec.log(path, rr.SeriesLines(names=names, colors=colours), static=True)


class _PartLogger:
    """What the world's and a follower's logger share: their events, and close()."""

    def event(self, k: int, t: float, text: str, level: str = "WARN") -> None:
        self._events.append((k, t, text, level))

    def _send_events(self, path: str) -> None:
        """Send the queued (k, t, text, level) events to ``path``, and forget them."""
        if self._events:
            ks, ts, texts, levels = zip(*self._events)
            self.rec.send_columns(path, indexes=_indexes(ks, ts),
                                  columns=rr.TextLog.columns(text=list(texts), level=list(levels)))
            self._events = []

    def close(self) -> None:
        """Send what is buffered (the stream stays open: :func:`close_recording` closes it)."""
        self.flush()
        self.rec.flush()


# ---- the world (sim server) ---------------------------------------------------------------
class WorldLogger(_PartLogger):
    """Ground truth: leaders, hull, followers (spheres of radius R, with trails), the hull's centre
    and its path, the Fig. 5/7/8 metrics, and collision / near-miss events.

    ``step(k, t, positions, leaders, estimates=None)`` at every control step (it keeps every
    ``every``-th), or ``log_series`` for a whole recorded run at once. Events are found on the kept
    samples (centre distance < 2R: collision; surface gap < ``near_miss_gap_m``, default R: near
    miss), once per pair and episode; ``event()`` logs any other the caller detects.
    """

    def __init__(self, rec: rr.RecordingStream, scenario, *, log_rate_hz: float | None = None,
                 batch: int = DEFAULT_BATCH, trail_s: float = 2.0, trail_rate_hz: float = 10.0,
                 near_miss_gap_m: float | None = None, centre_path: np.ndarray | None = None,
                 send_blueprint: bool = True):
        self.rec = rec
        self.n = scenario.team.followers
        self.m = scenario.team.leaders
        self.radius = scenario.team.radius_m
        self.two_r = 2.0 * self.radius
        self.d_r = scenario.sensing.detection_radius_m
        self.near = self.two_r + (self.radius if near_miss_gap_m is None else near_miss_gap_m)
        self.inradius = scenario.hull_inradius_m
        self.every = scenario.run.decimation(log_rate_hz)
        log_rate = scenario.run.control_rate_hz / self.every
        self.trail_stride = max(1, int(round(log_rate / trail_rate_hz)))
        self.trail_len = max(1, int(round(trail_s * log_rate)))
        self.path_stride = self.trail_stride
        self.path_len = int(round(scenario.leaders.period_s * log_rate))  # at most one period of the path
        self.batch = batch
        self.edges = list(combinations(range(self.m), 2))  # a tetrahedron's hull: every pair
        self._edge_index = np.array(self.edges, dtype=np.intp).reshape(-1)
        self._k, self._t, self._p, self._l, self._e = [], [], [], [], []
        self._hist = np.zeros((0, self.n, 3), np.float32)  # kept positions carried over for trails
        self._path = np.zeros((0, 3), np.float32)  # the centre's path so far (decimated)
        self._path_count = 0
        self._pair_state = np.zeros((self.n, self.n + self.m), np.int8)
        self._events: list = []
        self._has_path = centre_path is not None
        self._static(centre_path)
        if send_blueprint:
            rec.send_blueprint(blueprint(scenario))

    def _static(self, centre_path) -> None:
        rec, n, m = self.rec, self.n, self.m
        rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(Paths.LEADERS, rr.Points3D.from_fields(radii=[self.radius] * m, colors=[BLACK] * m,
                                                       labels=[f"l{j + 1}" for j in range(m)]), static=True)
        rec.log(Paths.FOLLOWERS, rr.Points3D.from_fields(radii=[self.radius] * n,
                                                         colors=[follower_colour(i) for i in range(n)],
                                                         labels=[f"f{i + 1}" for i in range(n)]), static=True)
        rec.log(Paths.HULL, rr.LineStrips3D.from_fields(colors=[BLACK], radii=[0.01]), static=True)
        rec.log(Paths.DETECTION_RADIUS, rr.Ellipsoids3D.from_fields(
            half_sizes=[[self.d_r] * 3] * n, colors=[(*follower_colour(i), 40) for i in range(n)],
            fill_mode="MajorWireframe", line_radii=[0.002] * n), static=True)
        rec.log(Paths.TRAILS, rr.LineStrips3D.from_fields(colors=[follower_colour(i) for i in range(n)],
                                                          radii=[0.015]), static=True)
        rec.log(Paths.CENTRE, rr.Points3D.from_fields(colors=[BLUE], radii=[0.06]), static=True)
        rec.log(Paths.CENTRE_TRAJECTORY, rr.LineStrips3D.from_fields(colors=[BLUE], radii=[0.008]), static=True)
        if centre_path is not None:
            rec.log(Paths.CENTRE_TRAJECTORY, rr.LineStrips3D([np.asarray(centre_path, np.float32)]), static=True)
        _series_style(rec, Paths.MAX_CENTRE_DISTANCE, ["max_i |p_i - c|"], [BLACK])
        _series_style(rec, Paths.INRADIUS, ["hull inradius"], [GREY])
        _series_style(rec, Paths.MIN_DISTANCE, ["min inter-agent distance"], [BLACK])
        _series_style(rec, Paths.TWO_R, ["2R"], [GREY])
        _series_style(rec, Paths.ESTIMATE_DISTANCE, [f"f{i + 1}" for i in range(n)],
                      [follower_colour(i) for i in range(n)])

    def step(self, k: int, t: float, positions, leaders, estimates=None) -> bool:
        """One control step's ground truth (positions (N,3), leaders (M,3), the followers' p^d (N,3)
        if known). Returns whether the sample was kept."""
        if k % self.every:
            return False
        self._k.append(k)
        self._t.append(t)
        self._p.append(np.array(positions, dtype=np.float32))
        self._l.append(np.array(leaders, dtype=np.float32))
        self._e.append(None if estimates is None else np.array(estimates, dtype=np.float32))
        if len(self._k) >= self.batch:
            self.flush()
        return True

    def log_series(self, steps, t, positions, leaders, estimates=None) -> None:
        """A whole run's kept samples at once: steps (T,), t (T,), positions (T,N,3), leaders (T,M,3)."""
        self.flush()
        est = None if estimates is None else np.asarray(estimates)
        for j in range(0, len(steps), self.batch):
            s = slice(j, j + self.batch)
            self._send(np.asarray(steps[s]), np.asarray(t[s]), np.asarray(positions[s], np.float32),
                       np.asarray(leaders[s], np.float32), None if est is None else est[s])

    def flush(self) -> None:
        if self._k:
            est = None if any(e is None for e in self._e) else np.stack(self._e)
            self._send(np.asarray(self._k), np.asarray(self._t), np.stack(self._p), np.stack(self._l), est)
            self._k, self._t, self._p, self._l, self._e = [], [], [], [], []
        self._send_events(Paths.EVENTS)

    # -- one batch --------------------------------------------------------------------------
    def _send(self, ks, ts, P, L, E) -> None:
        rec, T = self.rec, len(ks)
        if T == 0:
            return
        idx = _indexes(ks, ts)
        C = L.astype(np.float64).mean(axis=1)  # the hull's centre (sim_server.world.hull_centre)
        _send_points(rec, Paths.LEADERS, idx, L)
        _send_points(rec, Paths.FOLLOWERS, idx, P)
        rec.send_columns(Paths.DETECTION_RADIUS, indexes=idx,
                         columns=rr.Ellipsoids3D.columns(centers=P.reshape(-1, 3)).partition([self.n] * T))
        _send_points(rec, Paths.CENTRE, idx, C[:, None, :])
        hull = L[:, self._edge_index].reshape(-1, 2, 3)  # (T E, 2, 3)
        _send_strips(rec, Paths.HULL, idx, hull, [len(self.edges)] * T)
        self._send_trails(idx, P)
        if not self._has_path:
            self._send_path(ks, ts, C)
        A = np.concatenate([P, L], axis=1).astype(np.float64)
        D = np.linalg.norm(P.astype(np.float64)[:, :, None, :] - A[:, None, :, :], axis=-1)  # (T, N, N+M)
        valid = np.triu(np.ones((self.n, self.n + self.m), bool), k=1)  # follower pairs once, all leader pairs
        dmin = np.where(valid, D, np.inf).reshape(T, -1).min(axis=1)
        _send_scalars(rec, Paths.MAX_CENTRE_DISTANCE, idx,
                      np.linalg.norm(P.astype(np.float64) - C[:, None, :], axis=-1).max(axis=1))
        _send_scalars(rec, Paths.INRADIUS, idx, np.full(T, self.inradius))
        _send_scalars(rec, Paths.MIN_DISTANCE, idx, dmin)
        _send_scalars(rec, Paths.TWO_R, idx, np.full(T, self.two_r))
        if E is not None:
            _send_scalars(rec, Paths.ESTIMATE_DISTANCE, idx,
                          np.linalg.norm(np.asarray(E, np.float64) - C[:, None, :], axis=-1))
        self._find_events(ks, ts, D, valid)
        self._send_events(Paths.EVENTS)

    def _send_trails(self, idx: list, P) -> None:
        """Each follower's last ``trail_s`` at ``trail_rate_hz``, ending at its current position.

        Every strip has the same number of points (the first sample repeats until the history
        fills), so the whole batch is one (T N, W, 3) array: the SDK's fast path."""
        H = np.concatenate([self._hist, P])
        G = len(self._hist) + np.arange(len(P))
        back = self.trail_stride * np.arange(self.trail_len // self.trail_stride, -1, -1)
        take = np.maximum(G[:, None] - back[None, :], 0)  # (T, W)
        strips = H[take].transpose(0, 2, 1, 3).reshape(-1, len(back), 3)  # (T N, W, 3)
        _send_strips(self.rec, Paths.TRAILS, idx, strips, [self.n] * len(P))
        self._hist = H[-self.trail_len:]

    def _send_path(self, ks, ts, C) -> None:
        """The centre's path so far (decimated, at most one period), one frame per batch."""
        take = (self._path_count + np.arange(len(ks))) % self.path_stride == 0
        self._path_count += len(ks)
        self._path = np.concatenate([self._path, C[take].astype(np.float32)])[-max(2, self.path_len // self.path_stride):]
        strip = np.concatenate([self._path, C[-1:].astype(np.float32)])
        _send_strips(self.rec, Paths.CENTRE_TRAJECTORY, _indexes(ks[-1:], ts[-1:]), [strip], [1])

    def _find_events(self, ks, ts, D, valid) -> None:
        state = np.where(D < self.two_r, 2, np.where(D < self.near, 1, 0)).astype(np.int8) * valid
        prev = np.concatenate([self._pair_state[None], state[:-1]])
        self._pair_state = state[-1]
        for j, a, b in zip(*np.nonzero(state > prev)):
            other = f"f{b + 1}" if b < self.n else f"l{b - self.n + 1}"
            d = D[j, a, b]
            if state[j, a, b] == 2:
                text, level = f"collision f{a + 1}-{other}: centre distance {d:.3f} m < 2R = {self.two_r:.3f} m", "ERROR"
            else:
                text, level = (f"near miss f{a + 1}-{other}: centre distance {d:.3f} m "
                               f"(surface gap {d - self.two_r:.3f} m)"), "WARN"
            self._events.append((int(ks[j]), float(ts[j]), text, level))


# ---- one follower ---------------------------------------------------------------------------
_BREACHES = (("consensus_breaches", "consensus"), ("distance_breaches", "distance"), ("velocity_breaches", "velocity"))


class FollowerLogger(_PartLogger):
    """Follower i's internals: p^d (3D), its detections (3D), e^d with rho^d, e^v with rho^v, u,
    v_col, the consensus ratio, and funnel breach / recovery events.

    ``step(k, t, obs, status, counters=None)``: ``obs`` a FollowerObservation (or None: no
    detections), ``status`` a FollowerStatus, ``counters`` the follower's ``report()`` (or None: no
    breach events). A breach is a counter increment (seen at any step); its recovery is the first
    kept sample after it whose ratio (e/rho, or the consensus ratio) is below ``calm_ratio``.
    """

    def __init__(self, rec: rr.RecordingStream, i: int, scenario, *, log_rate_hz: float | None = None,
                 batch: int = DEFAULT_BATCH, calm_ratio: float = 0.9):
        self.rec = rec
        self.i = i
        self.every = scenario.run.decimation(log_rate_hz)
        self.batch = batch
        self.calm = calm_ratio
        self.paths = {leaf: Paths.follower(i, leaf) for leaf in FOLLOWER_LEAVES}
        self.neighbors = list(scenario.neighbors[i])
        self._counts = {key: 0 for key, _ in _BREACHES}
        self._open: set[str] = set()  # funnels breached and not yet recovered
        self._events: list = []
        self._reset()
        c = follower_colour(i)
        rec.log(self.paths["estimate"], rr.Points3D.from_fields(colors=[c], radii=[0.07], labels=[f"p{i + 1}^d"], show_labels=False),
                static=True)
        rec.log(self.paths["funnel"], rr.Ellipsoids3D.from_fields(colors=[(*c, 60)], fill_mode="MajorWireframe",
                                                                  line_radii=[0.003]), static=True)
        rec.log(self.paths["detections"], rr.Points3D.from_fields(colors=[c], radii=[0.03]), static=True)
        _series_style(rec, self.paths["distance"], ["e^d", "rho^d"], [BLUE, RED])
        _series_style(rec, self.paths["velocity"], ["e^v", "rho^v"], [BLUE, RED])
        _series_style(rec, self.paths["command"], ["u_x", "u_y", "u_z"], [RED, (44, 160, 44), BLUE])
        _series_style(rec, self.paths["repulsion"], ["v_col,x", "v_col,y", "v_col,z"], [RED, (44, 160, 44), BLUE])
        _series_style(rec, self.paths["consensus_ratio"], [f"f{i + 1}"], [c])
        for j in self.neighbors:
            _series_style(rec, Paths.follower(i, f"consensus/f{j + 1}"),
                          ["|e_x|", "|e_y|", "|e_z|", "rho_x", "rho_y", "rho_z"], [BLUE, BLUE, BLUE, RED, RED, RED])

    def _reset(self) -> None:
        self._k, self._t, self._det, self._edges = [], [], [], []
        self._est, self._dist, self._vel, self._u, self._vcol, self._cons = [], [], [], [], [], []

    def step(self, k: int, t: float, obs, status, counters: dict | None = None, consensus=None) -> bool:
        """``consensus``: (errors, funnels), each (|N_i^f|, 3), for the edges to ``scenario.neighbors[i]``
        in that order, or None (not logged this step)."""
        if counters is not None:
            self._check_breaches(k, t, counters)
        if k % self.every:
            return False
        self._k.append(k)
        self._t.append(t)
        if obs is not None:
            self._det.append(np.array(obs.detections, dtype=np.float32).reshape(-1, 3))
        self._est.append(status.estimate.tolist())
        self._dist.append((status.distance_error, status.distance_funnel))
        self._vel.append((status.velocity_error, status.velocity_funnel))
        self._u.append(status.command.tolist())
        self._vcol.append(status.repulsive_velocity.tolist())
        self._cons.append(status.consensus_ratio)
        if consensus is not None:
            err, rho = consensus
            self._edges.append(np.concatenate([np.abs(np.asarray(err, np.float64)), np.asarray(rho, np.float64)],
                                              axis=1))
        if self._open:
            self._check_recoveries(k, t, status)
        if len(self._k) >= self.batch:
            self.flush()
        return True

    def log_series(self, steps, t, *, estimate=None, distance=None, velocity=None, command=None,
                   repulsion=None, consensus_ratio=None) -> None:
        """A whole run's kept samples: estimate (T,3), distance / velocity (T,2) [error, funnel],
        command / repulsion (T,3), consensus_ratio (T,); None fields are not logged."""
        self.flush()
        self._send_fields(_indexes(steps, t), estimate, distance, velocity, command, repulsion, consensus_ratio)

    def flush(self) -> None:
        if self._k:
            idx = _indexes(self._k, self._t)
            if len(self._det) == len(self._k):
                _send_points(self.rec, self.paths["detections"], idx, self._det)
            if len(self._edges) == len(self._k):
                per_edge = np.stack(self._edges)  # (T, deg, 6)
                for e, j in enumerate(self.neighbors):
                    _send_scalars(self.rec, Paths.follower(self.i, f"consensus/f{j + 1}"), idx, per_edge[:, e, :])
            self._send_fields(idx, self._est, self._dist, self._vel, self._u, self._vcol, self._cons)
            self._reset()
        self._send_events(self.paths["events"])

    def _send_fields(self, idx: list, est, dist, vel, u, vcol, cons) -> None:
        rec, p = self.rec, self.paths
        for leaf, vals in (("distance", dist), ("velocity", vel), ("command", u), ("repulsion", vcol),
                           ("consensus_ratio", cons)):
            if vals is not None:
                _send_scalars(rec, p[leaf], idx, vals)
        if est is not None:
            _send_points(rec, p["estimate"], idx, np.asarray(est, np.float32).reshape(-1, 1, 3))
            if dist is not None:  # the sphere e^d < rho^d around p^d that p_i must stay inside
                rho = np.asarray(dist, np.float32).reshape(-1, 2)[:, 1]
                rec.send_columns(p["funnel"], indexes=idx, columns=rr.Ellipsoids3D.columns(
                    centers=np.asarray(est, np.float32).reshape(-1, 3), half_sizes=np.repeat(rho[:, None], 3, axis=1)))

    def _check_breaches(self, k, t, counters) -> None:
        for key, funnel in _BREACHES:
            c = counters.get(key, 0)
            if c > self._counts[key]:
                self._events.append((k, t, f"f{self.i + 1}: {funnel} funnel breached ({c} so far), recovered", "ERROR"))
                self._counts[key] = c
                self._open.add(funnel)

    def _check_recoveries(self, k, t, status) -> None:
        ratios = {"consensus": status.consensus_ratio,
                  "distance": status.distance_error / status.distance_funnel,
                  "velocity": status.velocity_error / status.velocity_funnel}
        for funnel in sorted(self._open):
            if ratios[funnel] < self.calm:
                self._events.append((k, t, f"f{self.i + 1}: {funnel} error back below {self.calm:g} of its funnel",
                                     "INFO"))
                self._open.discard(funnel)


# ---- every role in one stream (the in-process engine) ---------------------------------------
def edge_consensus(controller, t: float):
    """Follower i's G^f edges at time t: (|e_ij|-signed errors, funnels rho_ij), each (|N_i^f|, 3), in
    ``scenario.neighbors[i]`` order (eq. 2); None for a controller without eq. (2)'s estimator or
    before its funnels are sized. Reads the estimator (``estimator.last_ratio`` and ``funnel(t)``),
    changes nothing."""
    est = getattr(controller, "estimator", None)
    if est is None or not est.initialised:
        return None
    rho = est.funnel(t)
    return est.last_ratio * rho, rho


class RunLogger:
    """World and every follower into one stream: ``step(k, t, positions, leaders, observations,
    statuses, counters=None, controllers=None)`` per control step, ``close()`` at the end."""

    def __init__(self, rec: rr.RecordingStream, scenario, *, log_rate_hz: float | None = None,
                 batch: int = DEFAULT_BATCH, **world_options):
        self.world = WorldLogger(rec, scenario, log_rate_hz=log_rate_hz, batch=batch, **world_options)
        self.followers = [FollowerLogger(rec, i, scenario, log_rate_hz=log_rate_hz, batch=batch)
                          for i in range(scenario.team.followers)]
        self.every = self.world.every

    def step(self, k, t, positions, leaders, observations=None, statuses=None, counters=None,
             controllers=None) -> bool:
        """``counters``: one ``report()`` dict per follower, or None; ``controllers``: the followers'
        controllers, read on kept steps for their per-edge consensus errors (:func:`edge_consensus`)."""
        if k % self.every and counters is None:
            return False
        kept = self.world.step(k, t, positions, leaders,
                               estimates=None if statuses is None else [s.estimate for s in statuses])
        if statuses is not None:
            n = len(statuses)
            obs = observations if observations is not None else [None] * n
            cs = counters if counters is not None else [None] * n
            edges = [edge_consensus(c, t) for c in controllers] if kept and controllers is not None else [None] * n
            for f, o, s, c, e in zip(self.followers, obs, statuses, cs, edges):
                f.step(k, t, o, s, c, consensus=e)
        return kept

    def close(self) -> None:
        self.world.flush()
        for f in self.followers:
            f.flush()
        self.world.rec.flush()


def log_timeseries(rec: rr.RecordingStream, scenario, ts: dict, *, every: int | None = None) -> None:
    """Log a finished run from its ``timeseries.npz`` arrays (any engine; what it lacks is left out).

    The samples are the recorder's: step k = index * ``every`` (default: the scenario's
    control / record rate ratio, as launch.analysis.metrics.Recorder keeps them).
    """
    every = scenario.run.decimation() if every is None else every
    t = np.asarray(ts["t"], dtype=np.float64)
    steps = np.arange(len(t), dtype=np.int64) * every
    est = ts.get("estimates")
    world = WorldLogger(rec, scenario)
    world.log_series(steps, t, ts["positions"], ts["leaders"], est)
    world.close()

    def pair(a, b):
        return None if a not in ts or b not in ts else np.stack([ts[a], ts[b]], axis=-1)

    dist, vel = pair("distance_error", "distance_funnel"), pair("velocity_error", "velocity_funnel")
    cons = ts.get("consensus_ratio")
    for i in range(scenario.team.followers):
        f = FollowerLogger(rec, i, scenario)
        f.log_series(steps, t, estimate=None if est is None else est[:, i],
                     distance=None if dist is None else dist[:, i], velocity=None if vel is None else vel[:, i],
                     consensus_ratio=None if cons is None else cons[:, i])
        f.close()
