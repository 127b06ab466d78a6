"""Figures 4-8 from a run folder, and ``corral report``."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from matplotlib.image import imread

from launch.analysis.verdict import completed
from launch.run import execute
from launch.cli import main as corral
from launch.analysis.figures import FIGURES, make_figures

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    code, out, summary = execute(command="run", scenario="paper-tuned", duration=2.0, out=out, quiet=True)
    assert completed(summary), summary["error"]
    return out


def _assert_pictures(paths, min_size=(200, 300)):
    assert sorted(p.name for p in paths) == sorted(FIGURES.values())
    for p in paths:
        assert p.is_file() and p.read_bytes()[:8] == PNG_SIGNATURE, p
        img = imread(p)
        assert img.ndim == 3 and img.shape[0] > min_size[0] and img.shape[1] > min_size[1], p
        assert img[..., :3].std() > 0.05, f"{p.name} looks blank"


@pytest.mark.slow
def test_nan_columns_and_partial_runs_still_give_every_figure(run, tmp_path):
    ts = dict(np.load(run / "timeseries.npz"))
    summary = json.loads((run / "summary.json").read_text())
    for key in ("estimates", "distance_error", "distance_funnel", "velocity_error", "velocity_funnel", "min_distance"):
        ts[key] = np.full_like(ts[key], np.nan)  # an engine that does not record them
    cut = {k: v[:7] for k, v in ts.items()}  # a failed run: a few samples
    del cut["max_centre_distance"]
    (tmp_path / "summary.json").write_text(json.dumps({**summary, "status": "failed", "scenario_file": "gone.toml"}))
    np.savez(tmp_path / "timeseries.npz", **cut)
    _assert_pictures(make_figures(tmp_path, radius_m=0.2, dpi=40), min_size=(100, 200))


@pytest.mark.slow
def test_report_prints_the_summary_and_rebuilds_real_pictures(run, capsys):
    shutil.rmtree(run / "figures", ignore_errors=True)
    assert corral(["report", str(run)]) == 0
    text = capsys.readouterr().out
    for start in ("status       degraded", "scenario     paper-tuned   engine inprocess   seed 1",
                  "duration     2 s simulated", "min distance", "collisions", "contained", "estimates", "breaches",
                  "peak accel", "finite", "digest", "figures", "series       201 samples, t = 0 .. 2 s (timeseries.npz)",
                  # 2 s: the team is inside from ~1.5 s, after the tail's start (1 s)
                  "verdict   degraded (exit 4): claims not met: contained, estimate_error", "  pass  collision_free"):
        assert any(line.startswith(start) for line in text.splitlines()), start
    assert "vs 2R = 0.4 m" in text and "Theorem 1 bound" in text
    _assert_pictures([run / "figures" / name for name in FIGURES.values()])


def test_report_refuses_a_bad_folder_naming_the_file(tmp_path, capsys):
    assert corral(["report", str(tmp_path / "nothing")]) == 2
    assert "nothing: no such run folder" in capsys.readouterr().err
    assert corral(["report", str(tmp_path)]) == 2
    assert f"{tmp_path / 'summary.json'}: missing" in capsys.readouterr().err
    (tmp_path / "summary.json").write_text("{not json")
    assert corral(["report", str(tmp_path)]) == 2
    assert "summary.json: not valid JSON" in capsys.readouterr().err
    (tmp_path / "summary.json").write_text("{}")
    (tmp_path / "timeseries.npz").write_bytes(b"garbage")
    assert corral(["report", str(tmp_path)]) == 2
    assert "timeseries.npz: unreadable" in capsys.readouterr().err
