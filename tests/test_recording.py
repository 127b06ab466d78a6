"""The Rerun recording contract: parts from several processes merge into one recording."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from launch.analysis.verdict import EXIT_CODES, completed
from launch.engines.inprocess import run_inprocess
from protocol.messages import FollowerObservation, FollowerStatus
from protocol.plumbing.rerun_log import (FollowerLogger, RunLogger, WorldLogger, close_recording, log_timeseries,
                                         merge_recordings, open_recording, recording_stats, rerun_binary, world_contents)
from protocol.recording import FOLLOWER_LEAVES, SIM_TIME, STEP, Paths, part_path
from protocol.scenario import load_scenario
from sim_server.world import tetrahedron_offsets

REPO = Path(__file__).resolve().parent.parent
RUN_ID = "test-run-0001"
DURATION = 0.5
BATCH = 16  # several flushes in a 51-sample run


def _scenario():
    return load_scenario("paper-tuned").replace(**{"run.duration_s": DURATION})


def _world_state(sc, k):
    """Synthetic ground truth: the team drifts along x; f2 runs into f1 (near miss, then collision)."""
    t = k * sc.dt
    c = np.array([t, 0.0, 0.0])
    leaders = c + tetrahedron_offsets(sc.leaders.edge_m)
    pos = c + np.array([[1.5 * i, 0.0, 2.0] for i in range(sc.team.followers)])
    pos[1, 0] = c[0] + 1.0 - 1.8 * t  # |f1 - f2| = 1 - 1.8 t: < 3R at t = 0.22 s, < 2R at t = 0.33 s
    return t, pos, leaders


def _follower_inputs(sc, i, k):
    t, pos, leaders = _world_state(sc, k)
    obs = FollowerObservation(follower=i, step=k, t=t, position=pos[i], velocity=np.zeros(3),
                              detections=pos[: k % 3], leader_positions=leaders[:1], leader_velocities=np.zeros((0, 3)))
    status = FollowerStatus(estimate=leaders.mean(axis=0) + 0.1 * i, leader_average=leaders.mean(axis=0),
                            distance_error=1.0 / (1.0 + t), distance_funnel=2.0 / (1.0 + t), velocity_error=0.1,
                            velocity_funnel=1.0, command=np.array([float(i), t, 0.0]), repulsive_velocity=np.zeros(3),
                            consensus_ratio=0.5)
    counters = {"distance_breaches": int(i == 0 and k >= 205), "velocity_breaches": 0, "consensus_breaches": 0}
    return t, obs, status, counters


def _follower_process(out: Path) -> None:
    """What a follower process does: its own stream and part file, no properties."""
    sc = _scenario()
    for i in range(sc.team.followers):
        rec = open_recording(RUN_ID, f"follower{i + 1}", out, send_properties=False)
        log = FollowerLogger(rec, i, sc, batch=BATCH)
        for k in range(sc.steps + 1):
            t, obs, status, counters = _follower_inputs(sc, i, k)
            log.step(k, t, obs, status, counters)
        log.close()
        close_recording(rec)


def _chunks(path: Path) -> dict[str, list]:
    by_entity: dict[str, list] = {}
    for ch in RrdReader(path).stream():
        by_entity.setdefault(ch.entity_path, []).append(ch)
    return by_entity


def _column(chunks, name: str) -> list:
    return [v for ch in chunks if not ch.is_static for v in ch.to_record_batch().column(name).to_pylist()]


@pytest.fixture(scope="module")
def merged(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    xdg = out / "xdg"
    env = {**os.environ, "PYTHONPATH": str(REPO), "XDG_CONFIG_HOME": str(xdg / "cfg"), "XDG_DATA_HOME": str(xdg / "data")}
    follower = subprocess.Popen([sys.executable, __file__, str(out)], env=env, cwd=REPO)
    sc = _scenario()
    rec = open_recording(RUN_ID, "world", out, send_properties=True)
    world = WorldLogger(rec, sc, batch=BATCH)
    kept, unchanged = 0, True
    for k in range(sc.steps + 1):
        t, pos, leaders = _world_state(sc, k)
        before = pos.copy()
        kept += world.step(k, t, pos, leaders, estimates=pos + 0.01)
        unchanged &= bool((pos == before).all())
    world.close()
    close_recording(rec)
    assert follower.wait(timeout=60) == 0
    parts = [part_path(out, "world")] + [part_path(out, f"follower{i + 1}") for i in range(sc.team.followers)]
    with pytest.MonkeyPatch.context() as mp:  # the rerun CLI's config folders, to see what it writes
        mp.setenv("XDG_CONFIG_HOME", env["XDG_CONFIG_HOME"])
        mp.setenv("XDG_DATA_HOME", env["XDG_DATA_HOME"])
        path = merge_recordings(parts, out / "recording.rrd")
    return {"path": path, "sc": sc, "kept": kept, "unchanged": unchanged, "xdg": xdg}


@pytest.mark.slow
def test_one_recording_with_every_role_and_both_timelines(merged):
    r = RrdReader(merged["path"])
    recs = r.recordings()
    assert [(s.application_id, s.recording_id) for s in recs] == [("corral", RUN_ID)]
    assert len(r.blueprints()) == 1  # sent by the world only
    chunks = _chunks(merged["path"])
    n = merged["sc"].team.followers
    world = {Paths.LEADERS, Paths.HULL, Paths.FOLLOWERS, Paths.TRAILS, Paths.CENTRE, Paths.CENTRE_TRAJECTORY,
             Paths.EVENTS, Paths.MAX_CENTRE_DISTANCE, Paths.INRADIUS, Paths.MIN_DISTANCE, Paths.TWO_R,
             Paths.ESTIMATE_DISTANCE}
    followers = {Paths.follower(i, leaf) for i in range(n) for leaf in FOLLOWER_LEAVES if leaf != "events"}
    assert world | followers <= set(chunks)
    for entity, chs in chunks.items():
        for ch in chs:
            if not ch.is_static:
                assert {"sim_time", "step"} <= set(ch.timeline_names), entity
    assert len(_column(chunks[Paths.FOLLOWERS], "step")) == merged["kept"] == int(DURATION * 100) + 1
    steps = _column(chunks[Paths.follower(n - 1, "distance")], "step")
    assert steps == list(range(0, merged["sc"].steps + 1, 10))  # decimated to run.record_rate_hz
    t_ns = [ch.to_record_batch().column("sim_time").cast(pa.int64()).to_pylist()
            for ch in chunks[Paths.FOLLOWERS] if not ch.is_static]
    assert max(max(x) for x in t_ns) == int(DURATION * 1e9)  # whole nanoseconds, rounded
    assert merged["unchanged"]


@pytest.mark.slow
def test_events_from_world_and_followers(merged):
    chunks = _chunks(merged["path"])
    world = [s for rows in _column(chunks[Paths.EVENTS], "TextLog:text") for s in rows]
    assert any(s.startswith("near miss f1-f2") for s in world)
    assert any(s.startswith("collision f1-f2") for s in world)
    f1 = [s for rows in _column(chunks[Paths.follower(0, "events")], "TextLog:text") for s in rows]
    assert any("distance funnel breached" in s for s in f1)
    assert Paths.follower(1, "events") not in chunks  # no breach, no event


@pytest.mark.slow
def test_merge_writes_no_analytics(merged):
    assert not [p for p in merged["xdg"].rglob("*") if p.is_file()]


@pytest.mark.slow
def test_logging_never_changes_the_trajectory_and_matches_timeseries(tmp_path):
    sc = load_scenario("paper-tuned").replace(**{"run.duration_s": 1.0})
    plain, _, _, err0 = run_inprocess(sc, seed=1)
    rec = open_recording("live", "inprocess", tmp_path / "live.rrd")
    loggers = [FollowerLogger(rec, i, sc) for i in range(sc.team.followers)]

    def hook(k, t, statuses):
        for f, s in zip(loggers, statuses):
            f.step(k, t, None, s)

    logged, _, _, err1 = run_inprocess(sc, seed=1, progress=hook)
    assert err0 is None and err1 is None
    assert logged.digest == plain.digest
    for f in loggers:
        f.close()
    ts = logged.timeseries()
    log_timeseries(rec, sc, {k: v for k, v in ts.items() if k != "estimates"})  # world + what ts holds
    close_recording(rec)
    chunks = _chunks(tmp_path / "live.rrd")
    live = np.array(_column(chunks[Paths.follower(2, "distance")], "Scalars:scalars"))
    n_kept = len(ts["t"])
    assert live.shape == (2 * n_kept, 2)  # the live log and log_timeseries, each every kept sample
    np.testing.assert_array_equal(live[:n_kept, 0], ts["distance_error"][:, 2])
    assert not _column(chunks[Paths.ESTIMATE_DISTANCE], "step")  # no estimates given: only its style
    assert len(_column(chunks[Paths.MIN_DISTANCE], "step")) == n_kept


def test_run_logger_puts_every_role_on_one_stream(tmp_path):
    sc = _scenario()
    rec = open_recording("one-stream", "inprocess", tmp_path)
    log = RunLogger(rec, sc, batch=BATCH)
    for k in range(sc.steps + 1):
        t, pos, leaders = _world_state(sc, k)
        inputs = [_follower_inputs(sc, i, k) for i in range(sc.team.followers)]
        log.step(k, t, pos, leaders, [x[1] for x in inputs], [x[2] for x in inputs], [x[3] for x in inputs])
    log.close()
    close_recording(rec)
    chunks = _chunks(part_path(tmp_path, "inprocess"))
    n_kept = int(DURATION * 100) + 1
    assert len(_column(chunks[Paths.ESTIMATE_DISTANCE], "step")) == n_kept
    assert len(_column(chunks[Paths.follower(4, "detections")], "step")) == n_kept
    assert _column(chunks[Paths.follower(0, "events")], "TextLog:text")


def test_merge_refuses_missing_parts(tmp_path):
    assert rerun_binary().is_file()
    with pytest.raises(FileNotFoundError, match="nope.rrd"):
        merge_recordings([tmp_path / "nope.rrd"], tmp_path / "out.rrd")


def test_skipped_steps_cost_nothing(tmp_path):
    sc = _scenario()
    rec = open_recording("skip", "world", tmp_path / "w.rrd")
    world = WorldLogger(rec, sc, send_blueprint=False)
    assert world.step(3, 0.003, None, None) is False  # not a kept step: inputs are not even read
    close_recording(rec)


# ---- the blueprint, read back from real runs -------------------------------------------------
RUN_S = 1.0


@pytest.fixture(scope="module")
def engine_runs(tmp_path_factory):
    """A processes run (1 + N OS processes, parts merged) and an in-process run, both recorded."""
    from launch.run import execute

    base = tmp_path_factory.mktemp("engines")
    os.environ.setdefault("CI", "1")
    made = {}
    for engine in ("processes", "inprocess"):
        code, out, summary = execute(command="run", scenario="paper-tuned", engine=engine, seed=1, duration=RUN_S,
                                     out=base / engine, quiet=True, rerun="save")
        assert completed(summary) and code == EXIT_CODES[summary["status"]], summary.get("error")
        made[engine] = out / "recording.rrd"
    return made


def _union(arr, i):
    """(kind, value) of row i of a Rerun TimeRangeBoundary (a dense union: CursorRelative, Absolute, Infinite)."""
    kind = arr.type[arr.type_codes[i].as_py()].name
    child = arr.field(arr.type_codes[i].as_py())
    return kind, child[arr.offsets[i].as_py()].as_py() if kind in ("CursorRelative", "Absolute") else None


def _blueprint(path: Path) -> dict:
    """Every blueprint entity's components (their last row, as an array of instances): /view/<id>, ..."""
    r = RrdReader(path)
    (store,) = r.blueprints()
    parts: dict[str, dict] = {}
    for ch in r.stream(store=store):
        b = ch.to_record_batch()
        for name in b.schema.names:
            if ":" in name:
                parts.setdefault(ch.entity_path, {})[name.split(":", 1)[1]] = b.column(name)[b.num_rows - 1].values
    return parts


def _matches(query: list[str], origin: str, entity: str) -> bool:
    """Rerun's entity path filter: ``[+|-] /path`` exact or ``/path/**`` (it and every descendant); the
    last rule that matches decides; ``$origin`` stands for the view's origin. No other wildcard."""
    hit = False
    for rule in query:
        rule = rule.strip().replace("$origin", origin.rstrip("/") or "")
        sign, path = (rule[0], rule[1:].strip()) if rule[:1] in "+-" else ("+", rule)
        path = "/" + path.strip("/") if path not in ("/**", "**") else "/**"
        if path == "/**":
            ok = True
        elif path.endswith("/**"):
            root = path[:-3]
            ok = entity == root or entity.startswith(root + "/")
        else:
            ok = entity == path
        if ok:
            hit = sign == "+"
    return hit


def _logged(path: Path) -> dict[str, tuple[int, int]]:
    """Entities with data over time: (first, last) sim_time [ns]."""
    span: dict[str, tuple[int, int]] = {}
    for ch in RrdReader(path).stream():
        if ch.is_static:
            continue
        t = ch.to_record_batch().column(SIM_TIME).cast(pa.int64()).to_numpy()
        lo, hi = span.get(ch.entity_path, (t.min(), t.max()))
        span[ch.entity_path] = (min(lo, t.min()), max(hi, t.max()))
    return span


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["processes", "inprocess"])
def test_every_view_shows_logged_entities_and_every_plot_spans_the_run(engine_runs, engine):
    path = engine_runs[engine]
    bp, logged = _blueprint(path), _logged(path)
    end_ns = int(RUN_S * 1e9)
    views = {e: c for e, c in bp.items() if e.count("/") == 2 and e.startswith("/view/")}
    kinds = {c["class_identifier"][0].as_py() for c in views.values()}
    assert {"3D", "TimeSeries", "TextLog"} <= kinds and len(views) >= 30
    assert bp["/time_panel"]["timeline"][0].as_py() == SIM_TIME
    sc = _scenario()
    for view, c in views.items():
        name, origin = c["display_name"][0].as_py(), c["space_origin"][0].as_py()
        query = bp[f"{view}/ViewContents"]["query"].to_pylist()
        shown = [e for e in logged if _matches(query, origin, e)]
        assert shown, f"{engine}: view {name!r} ({query}, origin {origin}) shows no logged entity"
        kind = c["class_identifier"][0].as_py()
        if kind == "3D":
            want = set(world_contents(sc.team.followers))
            assert set(shown) == want, f"{engine}: 3D view misses {sorted(want - set(shown))}"
        if kind != "TimeSeries":
            continue
        axis = bp[f"{view}/TimeAxis"]["view_range"]  # the x axis opens on the whole run
        assert _union(axis.field("start"), 0) == ("Absolute", 0), name
        kind, end = _union(axis.field("end"), 0)
        assert kind == "Absolute" and end_ns <= end <= 1.05 * end_ns, (name, kind, end)
        ranges = bp[f"{view}/VisibleTimeRanges"]["ranges"]
        timelines = ranges.field("timeline").to_pylist()
        for timeline in (SIM_TIME, STEP):  # and queries every sample, whichever timeline is active
            rng, j = ranges.field("range"), timelines.index(timeline)
            assert _union(rng.field("start"), j)[0] == _union(rng.field("end"), j)[0] == "Infinite", (name, timeline)
        for e in shown:  # the data behind it spans the run too
            assert logged[e] == (0, end_ns), f"{engine}: {e} in {name!r} covers {logged[e]} ns"


@pytest.mark.slow
def test_every_engine_logs_the_same_entity_tree(engine_runs):
    trees = {engine: set(_logged(path)) for engine, path in engine_runs.items()}
    assert trees["processes"] == trees["inprocess"], trees["processes"] ^ trees["inprocess"]
    sc = _scenario()
    edges = {Paths.follower(i, f"consensus/f{j + 1}") for i in range(sc.team.followers) for j in sc.neighbors[i]}
    assert edges <= trees["inprocess"]  # the per-edge consensus errors, in-process too


@pytest.mark.slow
def test_the_merged_recording_is_compacted(engine_runs):
    text = recording_stats(engine_runs["processes"])
    bound = int(re.search(r"theoretical lower bound:\s*([\d\s]+?) chunks", text)[1].replace(" ", ""))
    effective = int(re.search(r"effective:\s*([\d\s]+?) chunks", text)[1].replace(" ", ""))
    assert 0 < bound <= effective <= 2 * bound, text[-600:]


def test_the_blueprint_filter_is_rerun_s():
    assert _matches(["/world/**"], "/", "/world/hull") and _matches(["/world/**"], "/", "/world")
    assert not _matches(["/followers/*/estimate"], "/", "/followers/f1/estimate")  # what issue 19 found
    assert _matches(["$origin/**"], "/followers/f1/consensus", "/followers/f1/consensus/f2")
    assert not _matches(["/world/**", "- /world/trails"], "/", "/world/trails")


# ---- flight: the followers' internals reach whoever records ---------------------------------
def _status(i: int, funnel: float = 1.5) -> FollowerStatus:
    return FollowerStatus(estimate=np.array([1.0, 2.0, 3.0]) + i, leader_average=np.zeros(3), distance_error=0.3,
                          distance_funnel=funnel, velocity_error=0.1, velocity_funnel=1.0, command=np.ones(3),
                          repulsive_velocity=np.zeros(3), consensus_ratio=0.5)


def test_flight_followers_send_their_estimates_and_funnels_decimated_to_the_recorder():
    import zenoh

    from protocol import wire
    from protocol.keys import RunKeys, all_status_key, status_key
    from protocol.plumbing.ports import free_loopback_endpoint
    from protocol.plumbing.status_relay import StatusBoard, publish_status
    from protocol.transport import zenoh_config

    sc = load_scenario("paper-tuned").replace(**{"run.duration_s": 1.0})  # 1 kHz control, 100 Hz record
    keys, ep = RunKeys("relay-test"), free_loopback_endpoint()
    board, steps = StatusBoard(keys, sc.team.followers), []

    def drain(sub) -> None:
        while (got := sub.try_recv()) is not None:
            key, buf = str(got.key_expr), got.payload.to_bytes()
            if board.take(key, buf) and key == status_key(keys, 1):
                steps.append(wire.decode_status_sample(buf, follower=1)[0])

    with zenoh.open(zenoh_config(listen=[ep])) as rec_s, zenoh.open(zenoh_config(connect=[ep])) as pub_s:
        sub = rec_s.declare_subscriber(all_status_key(keys))
        deadline = time.monotonic() + 30
        while not steps and time.monotonic() < deadline:  # until the link is up: step 0 again
            publish_status(pub_s, keys, sc, 1, 0, _status(1))
            time.sleep(0.05)
            drain(sub)
        assert steps, "no status arrived over loopback in 30 s"
        for k in range(1, 31):  # 30 control steps at 1 kHz: only k = 10, 20, 30 go out (100 Hz)
            publish_status(pub_s, keys, sc, 1, k, _status(1, funnel=1.0 + k))
        pub_s.put(status_key(keys, 2), wire.encode_status(follower=3, step=0, status=_status(3), counters={}))
        pub_s.put(status_key(keys, 2), wire.encode_status(follower=2, step=0, status=_status(2, funnel=np.nan),
                                                          counters={}))
        pub_s.put(status_key(keys, 2), b"garbage")
        while (sum(board.rejected.values()) < 3 or steps[-1] != 30) and time.monotonic() < deadline:
            drain(sub)
            time.sleep(0.01)
    assert [k for k in steps if k] == [10, 20, 30]  # decimated to the record rate, in order
    assert board.team.distance_funnel[1] == 31.0 and board.team.estimate[1].tolist() == [2.0, 3.0, 4.0]
    assert np.isnan(board.team.distance_funnel[[0, 2, 3, 4]]).all()  # never heard, or only refused
    assert board.rejected == {"wrong_follower": 1, "not_finite": 1, "truncated": 1}


# ---- corral view ---------------------------------------------------------------------------
def test_view_refuses_a_missing_recording_or_a_bad_size_in_one_line(tmp_path, capsys):
    from launch.cli import main

    assert main(["view", str(tmp_path / "nope")]) == 2
    assert main(["view", str(tmp_path), "--screenshot", str(tmp_path / "shots"), "--size", "big"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "recording.rrd" in err[0] and "--size" in err[1]
    assert "Traceback" not in "".join(err)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium (apt-get install -y chromium)")
def test_view_screenshots_the_loaded_recording_in_headless_chromium(engine_runs, tmp_path):
    from launch.analysis.view import screenshots

    out = engine_runs["inprocess"].parent
    (png,) = screenshots(out, tmp_path, width=1200, height=800, timeout_s=900, tabs=False)
    from matplotlib.image import imread

    img = imread(png)[..., :3]
    assert img.shape[:2] == (800, 1200)
    # loaded: the viewer's light panels fill most of the page (its loading screen is near-black)
    assert float(img.mean()) > 0.5 and float(img.std()) > 0.05


if __name__ == "__main__":  # the follower "process" of the merged fixture
    _follower_process(Path(sys.argv[1]))
