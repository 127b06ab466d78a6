"""Golden trajectory digests: the numbers every engine must keep, pinned before the one-step-path redesign.

Each digest is the SHA-256 of a run's float64 trajectory (launch's Recorder.digest) in-process, seed 1.
A refactor that changes one rounding anywhere in the closed loop changes the digest; the processes
engine is held to the in-process digest by tests/test_runtime.py, so these pin both.
"""

from __future__ import annotations

import pytest

from protocol.scenario import load_scenario
from launch.engines.inprocess import run_inprocess

GOLDEN = [
    # (scenario, duration [s], overrides, digest)
    ("paper-tuned", 2.0, {}, "a3b3318459adff3be610b026564dc9776d25bbedc27185be1d39fc79a7b9b6ba"),
    ("paper", 2.0, {}, "4a89fb7b2be15bc638ca2c56107b5349f8d0598bd38f6501bb93cee9667ec196"),
    ("paper-tuned", 2.0, {"physical.gamma": 0.0}, "03a7f6bc419c3c71c921ebd913707e25c8b860e3616f896b15b25bf558be5a89"),
    ("paper-tuned", 2.0, {"controller.kind": "prescribed_time"},
     "f213884c615b6d884d551a63638af99e52c7eacf322baff861fd544615b03dad"),
    ("paper-tuned", 2.0, {"controller.kind": "prescribed_time_repulsive"},
     "1fcde3315fba7c55910c02d7c8314d843f4d2d34e0ecbb91d3fe2d2795692ac9"),
    ("flight", 5.0, {}, "356f1f775f1572b06ffc4b5fa5f007438dcca6a20524d234fc017b43e0414c26"),
]

GOLDEN_FULL = [
    ("paper-tuned", 20.0, {}, "14bea2861c6958e28ad7342913f56be56eb163a2e67eba5932a9aa916704f1be"),
    ("paper", 20.0, {}, "3a71e38028b9694f69677fb88618d1f2329dd66bd5ea3d3704865d06b56a6435"),
    ("flight", 20.0, {}, "5a028118cd87ba23a708c094de038f353e4d245f524c24dd3d9ac4bc6569f2e8"),
]


def _digest(name: str, duration: float, overrides: dict) -> str:
    sc = load_scenario(name).replace(**{"run.duration_s": duration, **overrides})
    rec, _, _, error = run_inprocess(sc, seed=1)
    assert error is None, error
    return rec.digest


def _id(case) -> str:
    name, duration, overrides, _ = case
    return f"{name}-{duration:g}s" + "".join(f"-{k}={v}" for k, v in overrides.items())


@pytest.mark.parametrize("case", GOLDEN, ids=_id)
def test_golden_digest(case):
    name, duration, overrides, digest = case
    assert _digest(name, duration, overrides) == digest


@pytest.mark.slow
@pytest.mark.parametrize("case", GOLDEN_FULL, ids=_id)
def test_golden_digest_full_run(case):
    name, duration, overrides, digest = case
    assert _digest(name, duration, overrides) == digest


def test_golden_cases_cover_every_controller_kind():
    from agents.controllers import KINDS
    kinds = {o.get("controller.kind", "proposed") for _, _, o, _ in GOLDEN}
    assert kinds == set(KINDS)
