"""The Rerun recording contract: parts from several processes merge into one recording."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from launch.engines.inprocess import run_inprocess
from protocol.messages import FollowerObservation, FollowerStatus
from protocol.recording import FOLLOWER_LEAVES, Paths, part_path
from protocol.plumbing.rerun_log import FollowerLogger, RunLogger, WorldLogger, close_recording, log_timeseries, merge_recordings, open_recording, rerun_binary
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


if __name__ == "__main__":  # the follower "process" of the merged fixture
    _follower_process(Path(sys.argv[1]))
