"""The end-of-run report of a run's process (protocol/reports.py): what the launcher reads instead of scraping prose."""

from __future__ import annotations

import math

import pytest

from protocol.reports import ProcessReport, ReportError, Refusals, read_reports


def _report(**changes) -> ProcessReport:
    fields = dict(role="f2", steps=1001, peak_rss_mib=181.5, loop_cpu_s=0.25,
                  counters={"contacts": 0, "worst_consensus_ratio": 0.68}, refused={"estimate": {"out_of_turn": 2}},
                  error=None)
    return ProcessReport(**(fields | changes))


def test_a_report_survives_its_file_exactly(tmp_path):
    refused = Refusals()
    for kind, reason in (("estimate", "truncated"), ("estimate", "truncated"), ("hello", "wrong_follower")):
        refused.count(kind, reason)
    r = _report(refused=refused, counters={"worst_distance_ratio": math.nan, "contacts": 3},
                loop_cpu_s=None, error="FollowerStopped: the sim server's liveliness token vanished")
    r.write(tmp_path / "f2.json")
    back = ProcessReport.read(tmp_path / "f2.json")
    assert back.refused == {"estimate": {"truncated": 2}, "hello": {"wrong_follower": 1}}
    assert back.counters["contacts"] == 3 and type(back.counters["contacts"]) is int
    assert math.isnan(back.counters["worst_distance_ratio"])  # a NaN ratio is carried, not turned into null
    assert back.model_copy(update={"counters": {}}) == r.model_copy(update={"counters": {}})
    assert back.stage_cpu_us is None  # not timed: absent
    timed = _report(stage_cpu_us={"receive": 9.5, "decode": 20.25, "control": 31.0, "other": 0.5})
    timed.write(tmp_path / "f3.json")
    assert list(ProcessReport.read(tmp_path / "f3.json").stage_cpu_us.items()) == list(timed.stage_cpu_us.items())


@pytest.mark.parametrize("text, field", [
    ('{"role": "f1"}', "steps"),  # fields missing
    (_report().model_dump_json().replace('"steps":1001', '"steps":-1'), "steps"),
    (_report().model_dump_json().replace('"steps":1001', '"steps":"1001"'), "steps"),  # strict: no coercion
    (_report().model_dump_json().replace('"estimate"', '"gossip"'), "refused"),  # not a kind of refusal
    (_report().model_dump_json().replace('"error":null', '"error":null,"extra":1'), "extra"),
    (_report().model_dump_json().replace('181.5', 'NaN'), "peak_rss_mib"),
    (_report(stage_cpu_us={"decode": 1.0}).model_dump_json().replace('1.0', '-1.0'), "stage_cpu_us"),
    (_report(stage_cpu_us={"decode": 1.0}).model_dump_json().replace('1.0', 'Infinity'), "stage_cpu_us"),
    ("done: 1001 steps answered, peak RSS 181.5 MiB", "report"),  # the old prose line is not a report
])
def test_a_malformed_report_is_refused_naming_the_field(tmp_path, text, field):
    (tmp_path / "f1.json").write_text(text)
    with pytest.raises(ReportError, match=field):
        ProcessReport.read(tmp_path / "f1.json")


def test_the_launcher_counts_a_bad_or_missing_report_and_keeps_the_others(tmp_path):
    _report(role="server").write(tmp_path / "server.json")
    _report(role="f1").write(tmp_path / "f1.json")
    (tmp_path / "f2.json").write_text('{"role": "f2", "steps": 3')  # cut short: the process died writing
    got, errors = read_reports({r: tmp_path / f"{r}.json" for r in ("server", "f1", "f2", "f3")})
    assert sorted(got) == ["f1", "server"] and got["f1"].steps == 1001
    assert sorted(errors) == ["f2", "f3"]
    assert "Invalid JSON" in errors["f2"] and "no report" in errors["f3"]


@pytest.mark.parametrize("module, extra", [("agents", ["--follower", "f1"]),
                                           ("launch.engines.serve", ["--out", "unused"])])
@pytest.mark.slow
def test_a_report_path_that_cannot_be_written_is_refused_before_the_run(tmp_path, module, extra):
    import subprocess
    import sys

    bad = tmp_path / "missing" / "f1.json"
    p = subprocess.run([sys.executable, "-m", module, "--run-id", "r", "--report", str(bad), *extra],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.strip().splitlines() == [f"refused: --report {bad}: no such folder"]
