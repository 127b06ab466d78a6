"""What `corral run` leaves behind: one Rerun recording from every process, figures, the same trajectory.

The processes engine runs for real (1 + N OS processes); the recording is read back
with rerun.chunk.RrdReader.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from matplotlib.image import imread
from rerun.chunk import RrdReader

from launch.analysis.verdict import EXIT_CODES
from launch.run import execute
from protocol.recording import FOLLOWER_LEAVES, Paths

pytestmark = pytest.mark.slow  # processes and a recording: the full suite runs it, not the fast loop

DURATION = 1.0
N = 5


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("outputs")
    os.environ.setdefault("CI", "1")  # the rerun CLI (merge) then writes no analytics
    made = {}
    for name, engine, rerun, figures in (("proc_save", "processes", "save", True),
                                         ("inproc_off", "inprocess", "off", False),
                                         ("inproc_save", "inprocess", "save", False)):
        code, out, summary = execute(command="run", scenario="paper-tuned", engine=engine, seed=1, duration=DURATION,
                                     out=base / name, quiet=True, rerun=rerun, figures=figures)
        # 1 s is too short for containment and Theorem 1's bound (the tail is t >= 0.5 s): completed, degraded
        assert code == EXIT_CODES["degraded"] and summary["status"] == "degraded", summary.get("error")
        made[name] = (out, summary)
    return made


def test_one_recording_holds_the_server_and_every_follower_on_sim_time(runs):
    out, summary = runs["proc_save"]
    path = out / "recording.rrd"
    assert summary["recording"] == str(path) and not (out / "rerun").exists()  # parts merged away
    reader = RrdReader(path)
    assert [(r.application_id, r.recording_id) for r in reader.recordings()] == [("corral", summary["run_id"])]
    entities: dict[str, set] = {}
    for ch in reader.stream():
        if not ch.is_static:
            entities.setdefault(ch.entity_path, set()).update(ch.timeline_names)
    world = {Paths.LEADERS, Paths.HULL, Paths.FOLLOWERS, Paths.CENTRE, Paths.MIN_DISTANCE}
    followers = {Paths.follower(i, leaf) for i in range(N) for leaf in ("estimate", "distance", "velocity", "command")}
    assert world <= set(entities), sorted(world - set(entities))
    assert followers <= set(entities), sorted(followers - set(entities))
    from protocol.scenario import load_scenario

    neighbors = load_scenario("paper-tuned").neighbors
    edges = {Paths.follower(i, f"consensus/f{j + 1}") for i in range(N) for j in neighbors[i]}
    assert edges <= set(entities), sorted(edges - set(entities))  # e_ij inside rho_ij, per G^f edge
    for entity in world | followers:
        assert {"sim_time", "step"} <= entities[entity], entity
    assert set(FOLLOWER_LEAVES) >= {"estimate", "distance"}


def test_logging_never_changes_the_trajectory(runs):
    digests = {name: s["trajectory_digest"] for name, (_, s) in runs.items()}
    assert len(set(digests.values())) == 1, digests


def test_the_run_leaves_real_figures(runs):
    out, summary = runs["proc_save"]
    pngs = sorted((out / "figures").glob("*.png"))
    names = {p.stem.split("_")[0] for p in pngs}
    assert {"fig4", "fig5", "fig6", "fig7", "fig8"} <= names
    assert sorted(map(str, pngs)) == sorted(summary["figures"])
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = imread(p)
        assert img.shape[0] > 200 and img.shape[1] > 200
        assert float(np.std(img[..., :3])) > 0.02, f"{p.name} looks blank"
    saved = json.loads((out / "summary.json").read_text())
    assert saved["figures"] == summary["figures"] and saved["engine"] == "processes"
