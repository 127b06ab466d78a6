"""Two followers in their own Linux network namespaces, joined through a secure Zenoh router, complete a run.

Secure as docs/security.md says to run across machines: ``corral secure init`` once, and each
namespace's follower handed ``ca.pem`` and only its own certificate and key.

The test makes the namespaces itself (ip netns + veth on a private 10.231.x.0/24
pair of links) and removes them afterwards; it is skipped, saying why, where
namespaces cannot be created (no root / no CAP_NET_ADMIN / no iproute2).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from launch.engines.inprocess import run_inprocess
from protocol.scenario import load_scenario

pytestmark = pytest.mark.slow  # processes and a recording: the full suite runs it, not the fast loop

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
DURATION = 0.3


def _ip(*args, ns: str | None = None) -> subprocess.CompletedProcess:
    cmd = (["ip", "netns", "exec", ns, "ip"] if ns else ["ip"]) + list(args)
    return subprocess.run(cmd, capture_output=True, text=True, timeout=10)


@pytest.fixture
def namespaces():
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (ip) is not installed")
    tag = f"c{os.getpid() % 100000}"
    made, links = [], []
    try:
        for k, name in enumerate(("a", "b"), start=1):
            ns = f"{tag}{name}"
            r = _ip("netns", "add", ns)
            if r.returncode:
                pytest.skip(f"cannot create a network namespace here: {r.stderr.strip()}")
            made.append(ns)
            host, peer = f"{tag}{name}0", f"{tag}{name}1"
            for args in (("link", "add", host, "type", "veth", "peer", "name", peer),
                         ("link", "set", peer, "netns", ns),
                         ("addr", "add", f"10.231.{k}.1/24", "dev", host), ("link", "set", host, "up")):
                r = _ip(*args)
                assert r.returncode == 0, (args, r.stderr)
            links.append(host)
            for args in (("addr", "add", f"10.231.{k}.2/24", "dev", peer), ("link", "set", peer, "up"),
                         ("link", "set", "lo", "up")):
                r = _ip(*args, ns=ns)
                assert r.returncode == 0, (args, r.stderr)
        yield made
    finally:
        for host in links:
            _ip("link", "del", host)
        for ns in made:
            _ip("netns", "del", ns)


def _own_identity(team: Path, role: str, folder: Path) -> Path:
    """A folder with the CA's certificate and only ``role``'s certificate and key (what that machine gets)."""
    folder.mkdir(mode=0o700)
    for name in ("ca.pem", f"{role}.pem", f"{role}.key"):
        shutil.copy2(team / name, folder / name)
    return folder


def test_followers_in_separate_namespaces_join_through_a_router(namespaces, tmp_path):
    ns_a, ns_b = namespaces
    team = tmp_path / "team"
    init = subprocess.run([PY, "-m", "launch.cli", "secure", "init", str(team)], cwd=ROOT,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=120)
    assert init.returncode == 0, init.stderr
    own = {i: _own_identity(team, f"f{i}", tmp_path / f"f{i}-only") for i in (1, 2)}
    port = 17000 + os.getpid() % 1000
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    run = ["--run-id", "netns", "--duration", str(DURATION), "--scenario", "paper-tuned"]
    local = f"tcp/127.0.0.1:{port}"
    procs: list[subprocess.Popen] = []

    def spawn(cmd, name):
        log = open(tmp_path / f"{name}.log", "w")
        p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    try:
        router = spawn([PY, "-m", "launch.cli", "router", "--listen", local, "--listen", f"tcp/10.231.1.1:{port}",
                        "--listen", f"tcp/10.231.2.1:{port}", "--secure", str(team), "--run-id", "netns"], "router")
        deadline = time.monotonic() + 60
        while "ready" not in (tmp_path / "router.log").read_text():
            assert router.poll() is None and time.monotonic() < deadline, (tmp_path / "router.log").read_text()
            time.sleep(0.05)
        server = spawn([PY, "-m", "launch.engines.serve", *run, "--out", str(tmp_path / "out"), "--connect", local,
                        "--stall-timeout", "10", "--secure", str(team)], "server")
        for i, ns, ep in ((1, ns_a, f"tcp/10.231.1.1:{port}"), (2, ns_b, f"tcp/10.231.2.1:{port}"),
                          (3, None, local), (4, None, local), (5, None, local)):
            cmd = [PY, "-m", "agents", *run, "--follower", f"f{i}", "--connect", ep, "--secure", str(own.get(i, team))]
            spawn((["ip", "netns", "exec", ns] if ns else []) + cmd, f"f{i}")
        code = server.wait(timeout=240)
        logs = {p.name: p.read_text() for p in tmp_path.glob("*.log")}
        assert code == 0, logs
        for p in procs[2:]:
            assert p.wait(timeout=30) == 0, logs
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    sc = load_scenario("paper-tuned").replace(**{"run.duration_s": DURATION})
    assert s["status"] in ("ok", "degraded") and s["steps"] == sc.steps  # completed (a short run)
    assert s["rejected_setpoints"] == {}
    assert sorted(p.name for p in own[1].iterdir()) == ["ca.pem", "f1.key", "f1.pem"]
    assert s["trajectory_digest"] == run_inprocess(sc, seed=sc.seed)[0].digest
