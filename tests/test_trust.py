"""Trust on the wire (issue 15): real secure runs, really attacked from outside and from inside.

Each attack is a Zenoh session this test opens against a running ``corral run`` on loopback: a
rogue without the run's identity, or one holding a role's identity (the per-run folder the
launcher wrote, as a stolen key would be). Every wait is on a condition and bounded in time.
"""

from __future__ import annotations

import json
import stat
import struct
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from launch.analysis.verdict import EXIT_CODES, completed
from launch.engines.inprocess import run_inprocess
from launch.secure import issue_identities
from protocol import wire
from protocol.keys import RunKeys
from protocol.limits import WireLimits
from protocol.plumbing.ports import free_loopback_endpoint
from protocol.scenario import load_scenario
from protocol.transport import zenoh_config
from protocol.trust import Identity, Trust, identity_roles, role_permissions
from tests.test_runtime import PY, ROOT, _env, _finish, _joined, _launch, _log, _pids, _wait_for

DURATION = 6.0
"""Simulated seconds of an attacked run: long enough (a few seconds of wall time at the lockstep's speed on a fast
machine) for an attacker to link to every process and to hear the run's messages before it ends."""
SC = load_scenario("paper-tuned").replace(**{"run.duration_s": DURATION})


@pytest.fixture(scope="module")
def clean_digest() -> str:
    return run_inprocess(SC, seed=1)[0].digest


def _listen_endpoints(out: Path) -> list[str]:
    """Every listening endpoint of a running run (what ``ps`` shows a local user): the server's and each
    follower's ``--listen``."""
    eps = []
    for pid in _pids(out).values():
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
        eps += [argv[i + 1] for i, a in enumerate(argv) if a == "--listen"]
    return eps


def _open(cfg: dict | zenoh.Config) -> zenoh.Session:
    return zenoh.open(cfg if isinstance(cfg, zenoh.Config) else zenoh.Config.from_json5(json.dumps(cfg)))


def _as_role(folder: Path, role: str, run_id: str, endpoints: list[str]) -> zenoh.Session:
    """A peer holding ``role``'s identity from ``folder``, linked to ``endpoints`` like a graph-topology peer."""
    trust = Trust.for_role(folder, role, keys=RunKeys(run_id), neighbors=SC.neighbors)
    return zenoh.open(zenoh_config(connect=endpoints, gossip=False, trust=trust))


def _peers(session) -> int:
    return len(list(session.info.peers_zid()))


def _start(tmp_path: Path, run_id: str, *, env: dict | None = None, duration: float = DURATION):
    """A secure (default) run on loopback, the server on a known endpoint; returns once every follower joined."""
    out = tmp_path / "run"
    cmd = [PY, "-m", "launch.cli", "run", "--engine", "processes", "--scenario", "paper-tuned", "--seed", "1",
           "--duration", str(duration), "--out", str(out), "--quiet", "--run-id", run_id,
           "--listen", free_loopback_endpoint(), "--rerun", "off", "--no-figures", "--stall-timeout", "20"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env={**_env(), **(env or {})}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: _joined(out), 180, "the followers to join")
    return proc, out


def _untouched(code: int, s: dict) -> bool:
    """The run completed (a 2 s run is degraded: too short for the containment claims) and every
    message was accepted, with the exit code its status gives."""
    return completed(s) and code == EXIT_CODES[s["status"]] and s["verdict"]["no_refusals"]["pass"] is True


def _summary(proc, out: Path) -> tuple[int, dict]:
    code, _, stderr = _finish(proc, 400)
    s = json.loads((out / "summary.json").read_text())
    return code, s


# ---- identities ------------------------------------------------------------------------------
@pytest.mark.slow
def test_identities_are_one_per_role_signed_by_the_run_ca_and_private_keys_are_owner_only(tmp_path):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    roles = identity_roles(5)
    folder = issue_identities(tmp_path / "ids", roles)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert not (folder / "ca.key").exists()  # a per-run CA signs nothing more
    ca = x509.load_pem_x509_certificate(Identity(folder, "server").ca_path.read_bytes())
    for role in roles:
        ident = Identity(folder, role)
        for secret in (ident.key_path, ident.password_path):
            assert stat.S_IMODE(secret.stat().st_mode) == 0o600
        cert = x509.load_pem_x509_certificate(ident.cert_path.read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        cert.verify_directly_issued_by(ca)
    assert stat.S_IMODE((folder / "users.txt").stat().st_mode) == 0o600
    with pytest.raises(FileExistsError):
        issue_identities(folder, roles)
    init = subprocess.run([PY, "-m", "launch.cli", "secure", "init", str(tmp_path / "team")], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=120)
    assert init.returncode == 0, init.stderr
    assert stat.S_IMODE((tmp_path / "team" / "ca.key").stat().st_mode) == 0o600
    assert "PRIVATE KEY" not in init.stdout + init.stderr


@pytest.mark.slow
def test_a_second_secure_run_into_the_same_out_gets_fresh_identities(tmp_path, clean_digest):
    """An earlier run left its certificates in OUT/identities (its keys deleted); the next run into the
    same --out issues a fresh set and runs (it raised FileExistsError with a traceback)."""
    certs = []
    for r in range(2):
        proc, out = _start(tmp_path, f"again{r}")
        code, s = _summary(proc, out)
        assert _untouched(code, s) and s["trajectory_digest"] == clean_digest, s.get("error")
        certs.append((out / "identities" / "ca.pem").read_bytes())
        assert not list((out / "identities").glob("*.key"))
    assert certs[0] != certs[1]


def test_each_role_may_put_and_hear_only_what_the_protocol_needs():
    keys = RunKeys("r")
    ke = zenoh.KeyExpr
    for i, nb in enumerate(SC.neighbors):
        p = role_permissions(keys, SC.neighbors, f"f{i + 1}")
        assert set(p.put) == {keys.estimate(i), keys.setpoint(i)}
        assert set(p.subscribe) == {keys.sensors(i)} | {keys.estimate(j) for j in nb}
        assert p.token == (keys.alive(f"f{i + 1}"),)
        others = [j for j in range(SC.team.followers) if j != i]
        for j in others:
            for key in (keys.estimate(j), keys.setpoint(j), keys.sensors(j)):
                assert not any(ke(a).includes(ke(key)) for a in p.put)
        assert not any(ke(a).includes(ke(keys.sensors(i))) for a in p.put)
    srv = role_permissions(keys, SC.neighbors, "server")
    assert set(srv.put) == {keys.sensors(i) for i in range(SC.team.followers)}
    assert all(ke(srv.subscribe[0]).includes(ke(keys.setpoint(i))) for i in range(SC.team.followers))
    assert not any(ke(s).includes(ke(keys.estimate(0))) for s in srv.subscribe)


# ---- attacks from outside the run ----------------------------------------------------------
@pytest.mark.slow
def test_a_rogue_without_the_runs_identity_opens_no_link_and_the_run_is_clean(tmp_path, clean_digest):
    proc, out = _start(tmp_path, "rogue")
    eps = _listen_endpoints(out)
    assert len(eps) == 1 + SC.team.followers  # given as tcp/ on the command lines; listened on as tls/
    tls = [e.replace("tcp/", "tls/") for e in eps]
    other_ca = issue_identities(tmp_path / "other", ["f1"])
    rogue_cfgs = {
        "plain tcp, no credentials": {"mode": "peer", "scouting": {"multicast": {"enabled": False}},
                                      "connect": {"endpoints": eps}},
        "TLS, trusting the run's CA, no certificate": {
            "mode": "peer", "scouting": {"multicast": {"enabled": False}}, "connect": {"endpoints": tls},
            "transport": {"link": {"tls": {"root_ca_certificate": str(out / "identities" / "ca.pem"),
                                           "verify_name_on_connect": False}}}},
    }
    rogues = {name: _open(cfg) for name, cfg in rogue_cfgs.items()}
    rogues["mTLS as f1, certificate of another CA"] = _as_role(other_ca, "f1", "rogue", eps)
    control = _as_role(out / "identities", "f3", "rogue", eps)  # the same endpoints do take a real identity
    try:
        _wait_for(lambda: _peers(control) == len(eps), 60, "the control session to link to every process")
        forged = wire.encode_estimate(wire.estimate_message(1, 0, len(SC.neighbors[1]), [float("nan")] * 6))
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:  # links would have formed by now (the control's did)
            assert {name: _peers(s) for name, s in rogues.items()} == {name: 0 for name in rogues}
            for s in rogues.values():
                s.put(RunKeys("rogue").estimate(1), forged)
            time.sleep(0.1)
    finally:
        for s in [*rogues.values(), control]:
            s.close()
    code, s = _summary(proc, out)
    assert _untouched(code, s), (s.get("error"), s["verdict"]["no_refusals"])
    assert s["security"].startswith("mTLS") and s["trajectory_digest"] == clean_digest
    assert not any(s["refused"].values()) and s["refused_from"] == {}
    assert not any((out / "identities").glob("*.key"))  # the run's private keys are gone with the run
    log = _log(out)
    assert "PRIVATE KEY" not in log and "--secure" not in log


@pytest.mark.slow
def test_f1s_identity_cannot_put_on_anyone_elses_keys(tmp_path, clean_digest):
    """The ACL drops f2/estimate, f3/setpoint and f1/sensors from f1's identity before any process reads
    them (nothing is counted anywhere), while a put on f1's own key reaches its two subscribers."""
    proc, out = _start(tmp_path, "confine")
    keys = RunKeys("confine")
    eps = _listen_endpoints(out)
    thief = _as_role(out / "identities", "f1", "confine", eps)
    try:
        _wait_for(lambda: _peers(thief) == len(eps), 60, "f1's identity to link to every process")
        ep = wire.MavlinkEndpoint(system=3, component=wire.ONBOARD_COMPONENT)
        bad = wire.encode_estimate(wire.estimate_message(1, 0, len(SC.neighbors[1]), [float("nan")] * 6))
        steer = wire.encode_setpoint(ep, follower=2, t=0.0, accel=(50.0, 0.0, 0.0))
        for _ in range(20):
            thief.put(keys.estimate(1), bad)
            thief.put(keys.setpoint(2), steer, attachment=b"x")
            thief.put(keys.sensors(0), b"forged sensors")
        thief.put(keys.estimate(0), b"f1's own key: delivered, and refused as malformed")
        _wait_for(lambda: _log(out).count("[server] @progress") > 0, 60, "the run to go on")
    finally:
        thief.close()
    code, s = _summary(proc, out)
    assert s["trajectory_digest"] == clean_digest
    # the one message on f1's own key reached f1's G^f neighbours and nobody else; the forged ones reached no one
    assert s["refused_from"] == {"f1": {"estimate": {"bad_magic": len(SC.neighbors[0])}}}
    assert {role for role, kinds in s["refused"].items() if kinds} == {f"f{j + 1}" for j in SC.neighbors[0]}
    assert s["status"] == "degraded" and code != 0 and s["tampering"]["followers"] == ["f1"]
    assert s["verdict"]["no_refusals"]["pass"] is False


# ---- a follower of the run that misbehaves ---------------------------------------------------
@pytest.mark.slow
def test_a_follower_sending_a_nan_estimate_is_refused_by_its_neighbours_and_named(tmp_path, clean_digest):
    proc, out = _start(tmp_path, "nan", env={"CORRAL_TEST_FAULT": "f1:nan_estimate@100"})
    code, s = _summary(proc, out)
    assert code != 0 and s["status"] == "degraded", s.get("error")
    assert s["tampering"]["followers"] == ["f1"] and "f1" in s["verdict"]["no_refusals"]["why"]
    assert s["verdict"]["no_refusals"]["pass"] is False and s["verdict"]["no_refusals"]["senders"] == ["f1"]
    assert s["refused_from"] == {"f1": {"estimate": {"nonfinite": len(SC.neighbors[0])}}}
    for j in SC.neighbors[0]:
        assert s["refused"][f"f{j + 1}"] == {"estimate": {"nonfinite": 1}}
    assert s["finite"] and s["steps"] == SC.steps and s["trajectory_digest"] != clean_digest


def _restep(buf: bytes, step: int) -> bytes:
    """A corral message with its header's step rewritten (header <2sBBHIH: the step is bytes 6-9)."""
    return buf[:6] + struct.pack("<I", step) + buf[10:]


@pytest.mark.slow
def test_replayed_and_step_rewritten_messages_are_refused_and_counted(tmp_path, clean_digest):
    """Real messages of f1 (heard with f2's and the server's identities) and of the server (heard with f1's),
    put again with the owners' identities: as they were (old steps) and with their step rewritten
    (ahead, past the run's end). Every one is refused and counted; the run completes untouched."""
    proc, out = _start(tmp_path, "replay")
    keys = RunKeys("replay")
    eps = _listen_endpoints(out)
    ids = out / "identities"
    ears = {role: _as_role(ids, role, "replay", eps) for role in ("f2", "server", "f1")}
    heard: dict[str, list] = {"estimate": [], "setpoint": [], "sensors": []}
    subs = [ears["f2"].declare_subscriber(keys.estimate(0), lambda m: heard["estimate"].append(m.payload.to_bytes())),
            ears["server"].declare_subscriber(keys.setpoint(0), lambda m: heard["setpoint"].append(
                (m.payload.to_bytes(), m.attachment.to_bytes()))),
            ears["f1"].declare_subscriber(keys.sensors(0), lambda m: heard["sensors"].append(m.payload.to_bytes()))]
    try:
        _wait_for(lambda: all(len(v) >= 5 for v in heard.values()), 120, "f1's and the server's messages")
        now = wire.read_estimate(heard["estimate"][-1])[1]
        # ahead: halfway to the run's end (now + 1000 was past the end when the listener heard late, a flake)
        ahead, beyond = now + (SC.steps - now) // 2, SC.steps + 7
        assert ahead > now + 100, f"heard f1 at step {now} of {SC.steps}: too late to test a step ahead"
        for est in heard["estimate"][:5]:
            for b in (est, _restep(est, ahead), _restep(est, beyond)):
                ears["f1"].put(keys.estimate(0), b)
        for sp, st in heard["setpoint"][:5]:
            for att in (st, _restep(st, ahead)):
                ears["f1"].put(keys.setpoint(0), sp, attachment=att)
        for sen in heard["sensors"][:5]:
            ears["server"].put(keys.sensors(0), sen)
        _wait_for(lambda: "[server] @progress" in _log(out), 60, "the run to go on")
    finally:
        for sub in subs:
            sub.undeclare()
        for s_ in ears.values():
            s_.close()
    code, s = _summary(proc, out)
    assert s["steps"] == SC.steps and s["trajectory_digest"] == clean_digest, s.get("error")
    f1 = s["refused_from"]["f1"]
    assert f1["estimate"]["stale_step"] >= 5 and f1["estimate"]["future_step"] >= 5
    assert f1["estimate"]["past_end"] >= 5
    assert f1["status"]["stale_step"] >= 5 and f1["status"]["future_step"] >= 5
    assert s["refused_from"]["server"]["sensors"]["stale_step"] >= 5
    assert s["status"] == "degraded" and code != 0


@pytest.mark.slow
def test_a_flood_on_every_key_of_a_follower_never_blames_an_innocent(tmp_path, clean_digest):
    """10,000 messages on each of f1's keys (estimate, setpoint, sensors) and 10,000 flaps of its token,
    from f1's identity: the run completes with the clean digest, or stops naming a key of f1."""
    proc, out = _start(tmp_path, "flood")
    keys = RunKeys("flood")
    eps = _listen_endpoints(out)
    f1 = _as_role(out / "identities", "f1", "flood", eps)
    count = 10_000
    try:
        _wait_for(lambda: _peers(f1) == len(eps), 60, "f1's identity to link to every process")
        for key in (keys.estimate(0), keys.setpoint(0), keys.sensors(0)):
            pub = f1.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for n in range(count):
                pub.put(b"flood %d" % n, attachment=b"flood")
            pub.undeclare()
        for _ in range(count):
            f1.liveliness().declare_token(keys.alive("f1")).undeclare()
    finally:
        f1.close()
    code, s = _summary(proc, out)
    innocent = [f"f{i}" for i in range(2, SC.team.followers + 1)]
    if s["status"] == "failed":
        assert s.get("flood_key", "").startswith(keys.root + "/f1/"), s.get("error")
        assert not any(f in s["error"] for f in innocent), s["error"]
    else:
        assert s["status"] == "degraded" and s["trajectory_digest"] == clean_digest
        assert s["tampering"]["followers"] == ["f1"]
        flood = s["refused_from"]["f1"]
        # every flooded message reached both of f1's G^f neighbours (estimate) and the server (setpoint)
        assert flood["estimate"] == {"truncated": count * len(SC.neighbors[0])}, flood
        assert flood["setpoint"] == {"undecodable": count}, flood
        assert "sensors" not in s["refused_from"].get("server", {})  # denied by the ACL: never delivered
    assert set(s["refused_from"]) == {"f1"} and code != 0


# ---- two runs, one id ------------------------------------------------------------------------
@pytest.mark.slow
def test_a_second_run_with_the_same_id_on_one_router_is_refused_at_start(tmp_path, clean_digest):
    team = tmp_path / "team"
    subprocess.run([PY, "-m", "launch.cli", "secure", "init", str(team)], cwd=ROOT, env=_env(), check=True,
                   capture_output=True, timeout=120)
    ep = free_loopback_endpoint()
    router = subprocess.Popen([PY, "-m", "launch.cli", "router", "--listen", ep, "--secure", str(team)], cwd=ROOT,
                              env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "ready" in router.stdout.readline()
        flags = ("--connect", ep, "--secure", str(team), "--rerun", "off", "--no-figures", "--stall-timeout", "20")
        first = _launch(tmp_path / "a", duration=DURATION, run_id="twice", extra=flags)
        _wait_for(lambda: _joined(tmp_path / "a"), 180, "the first run to be under way")
        second = _launch(tmp_path / "b", duration=DURATION, run_id="twice", extra=flags)
        code_b, _, err_b = _finish(second, 240)
        b = json.loads((tmp_path / "b" / "summary.json").read_text())
        code_a, _, err_a = _finish(first, 400)
        a = json.loads((tmp_path / "a" / "summary.json").read_text())
    finally:
        router.terminate()
        router.wait(timeout=30)
    assert code_b != 0 and b["status"] == "failed" and b["duplicate_run_id"], b.get("error")
    assert "already in use" in b["error"] and "twice" in b["error"]
    assert _untouched(code_a, a) and a["trajectory_digest"] == clean_digest, a.get("error")


@pytest.mark.slow
def test_flag_combinations_that_cannot_be_secure_are_refused_in_one_line(tmp_path):
    for extra, what in ((("--connect", "tcp/127.0.0.1:9"), "--connect"),
                        (("--auth", "usrpwd"), "--auth usrpwd")):
        r = subprocess.run([PY, "-m", "launch.cli", "run", "--duration", "0.1", "--out", str(tmp_path / "x"), *extra],
                           cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and what in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([PY, "-m", "agents", "--follower", "f1", "--run-id", "x", "--secure", str(tmp_path / "none")],
                       cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "ca.pem missing" in r.stderr and "Traceback" not in r.stderr


def test_the_wire_limits_of_every_bundled_scenario_leave_its_runs_far_inside():
    """The largest |position| component, speed and |u| measured on 20 s runs of seed 1 (docs/security.md;
    paper-tuned's speed and |u| are its gamma = 0 ablation's): every limit is at least ten times above."""
    measured = {"paper": (6.2, 7.9, 5_531.0), "paper-tuned": (6.2, 22.4, 28_208.0), "flight": (6.4, 2.5, 3.0)}
    for name, (p, v, u) in measured.items():
        lim = WireLimits.from_scenario(load_scenario(name))
        assert lim.position_m >= 10 * p and lim.speed_mps >= 10 * v and lim.accel_mps2 >= 10 * u, name
        assert lim.position_m < 1e3 and lim.speed_mps < 1e4  # and they refuse the 3e13 m of issue 15


@pytest.mark.slow
def test_user_password_over_a_router_authenticates_and_confines_too(tmp_path):
    """--auth usrpwd (router topologies): the same trajectory; a wrong password opens no link."""
    out = tmp_path / "run"
    proc = _launch(out, duration=0.3, run_id="usrpwd", extra=("--topology", "router", "--auth", "usrpwd", "--rerun",
                                                              "off", "--no-figures"))
    code, _, stderr = _finish(proc, 300)
    s = json.loads((out / "summary.json").read_text())
    assert _untouched(code, s), stderr[-2000:]
    assert s["security"].startswith("usrpwd") and not any(s["refused"].values())
    assert s["trajectory_digest"] == run_inprocess(SC.replace(**{"run.duration_s": 0.3}), seed=1)[0].digest
    ep = free_loopback_endpoint()
    ids = issue_identities(tmp_path / "ids", identity_roles(SC.team.followers))
    router = _open(zenoh_config(listen=[ep], router=True, trust=Trust.for_role(
        ids, "router", keys=RunKeys("usrpwd"), neighbors=SC.neighbors, mechanism="usrpwd")))
    try:
        with pytest.raises(zenoh.ZError):  # a client with no router it may link to fails at once
            _open({"mode": "client", "connect": {"endpoints": [ep]}, "scouting": {"multicast": {"enabled": False}},
                   "transport": {"auth": {"usrpwd": {"user": "f1", "password": "guessed"}}}})
        good = _open(zenoh_config(connect=[ep], client=True, trust=Trust.for_role(
            ids, "f1", keys=RunKeys("usrpwd"), neighbors=SC.neighbors, mechanism="usrpwd")))
        good.close()
    finally:
        router.close()


def test_refusals_are_kept_by_receiver_and_by_sender_and_decide_the_status():
    from launch.analysis.tampering import merge_refusals, tampering
    from launch.analysis.verdict import judge

    received, sent = merge_refusals({"f2": {"f1": {"estimate": {"nonfinite": 1}}},
                                     "f5": {"f1": {"estimate": {"nonfinite": 1}}, "server": {"sensors": {"stale_step": 2}}},
                                     "server": {"f3": {"status": {"future_step": 4}}}})
    assert received == {"f2": {"estimate": {"nonfinite": 1}}, "f5": {"estimate": {"nonfinite": 1}, "sensors": {"stale_step": 2}},
                        "server": {"status": {"future_step": 4}}}
    assert sent == {"f1": {"estimate": {"nonfinite": 2}}, "server": {"sensors": {"stale_step": 2}},
                    "f3": {"status": {"future_step": 4}}}
    named = tampering({"refused_from": sent})
    assert named["followers"] == ["f1", "f3"] and "nonfinite x2" in named["cause"]
    assert tampering({"refused_from": {}}) is None
    # the verdict: a run passing every other claim is degraded by refusals alone, and names the senders
    clean = {"steps": SC.steps, "finite": True, "error": None, "samples": SC.steps + 1, "min_distance_m": 1.0,
             "collisions": 0, "contained_from_s": 0.5, "tail_from_s": SC.run.duration_s / 2,
             "estimate_error_tail_m": 0.0, "theorem1_bound_m": 0.01, "consensus_breaches": 0,
             "distance_breaches": 0, "velocity_breaches": 0, "peak_accel_mps2": 0.1, "refused": {}}
    assert judge(clean, SC)[0] == "ok"
    status, verdict, cause = judge({**clean, "refused": received, "refused_from": sent}, SC)
    assert status == "degraded" and cause is None and verdict["no_refusals"]["senders"] == ["f1", "f3"]
    assert verdict["no_refusals"]["refused"] == 8 and "f3 (status: future_step x4)" in verdict["no_refusals"]["why"]
    assert judge({**clean, "finite": False}, SC)[0] == "failed"
    assert judge({**clean, "duplicate_run_id": True}, SC)[:3:2] == ("failed", "another run holds this run id")
    assert judge({**clean, "error": "lost f2", "refused": received, "refused_from": sent}, SC)[0] == "failed"

def test_a_stall_after_a_refused_setpoint_says_what_was_refused():
    """A follower whose answer was refused (an implausible acceleration, say) and that sends no valid one is
    reported as stalled with its refusal named, not as merely silent; a follower that sent nothing is not."""
    from sim_server.server import LockstepServer

    sc = load_scenario("paper-tuned")
    keys = RunKeys("stall-reasons")
    server = LockstepServer(sc, seed=1, session=None, keys=keys, stall_timeout_s=2.0, startup_timeout_s=2.0)
    server._refuse("f2", "setpoint", "out_of_bounds", keys.setpoint(1))
    err = str(server._stall(249, ["f2", "f3"]))
    assert "no valid setpoint for step 249" in err
    assert "f2's refused: setpoint out_of_bounds" in err and "f3's" not in err
    assert "refused" not in str(server._stall(249, ["f3"]))
