"""The ``processes`` engine: the launcher behind ``corral run``.

Spawns the sim server and one OS process per follower under one run id,
forwards their output with the process's name on every line (and keeps it in
OUT/run.log; a child's stderr is shown even with ``--quiet``), draws the server's
progress, reads each child's end-of-run report (protocol/reports.py, in OUT/reports/)
into summary.json, and supervises: the run's exit code is non-zero if any child fails,
and no child outlives the launcher (Ctrl-C, a killed child and a killed launcher
included: children are in their own session, are terminated on every exit path, and
ask the kernel for SIGTERM when their parent dies).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from launch.analysis.outputs import write_json_atomic
from launch.analysis.verdict import apply_verdict, exit_code
from launch.progress import ProgressBar
from protocol import wire
from protocol.keys import SERVER_ROLE, follower_name
from protocol.reports import read_reports
from protocol.transport import LOCKSTEP_ZENOH_RUNTIME
from protocol.plumbing.scheduling import SCHEDULING
from protocol.plumbing.ports import free_loopback_endpoint

__all__ = ["run_processes", "LaunchOptions", "OptionError", "new_run_id", "TOPOLOGIES", "graph_endpoints", "child_env"]


def new_run_id(scenario_name: str) -> str:
    return f"{time.strftime('%Y%m%d-%H%M%S')}-{scenario_name}-{secrets.token_hex(3)}"


TOPOLOGIES = ("graph", "mesh", "router")


def graph_endpoints(neighbors: list[list[int]]) -> tuple[list[str], list[list[str]]]:
    """Topology graph's links: each follower's own endpoint, and those of the G^f neighbours it connects to.

    An edge is opened by its higher id, so each G^f edge is one link.
    """
    own = [free_loopback_endpoint() for _ in neighbors]
    return own, [[own[j] for j in nb if j < i] for i, nb in enumerate(neighbors)]


def child_env(base, *, lockstep: bool) -> dict:
    """The environment of a run's child process: this checkout first on PYTHONPATH, and for a lockstep
    server or follower Zenoh's one-worker runtime (LOCKSTEP_ZENOH_RUNTIME) unless the caller set its own."""
    env = dict(base)
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    if lockstep:
        env.setdefault("ZENOH_RUNTIME", LOCKSTEP_ZENOH_RUNTIME)
    return env


STARTUP_PER_FOLLOWER_S = 1.0
"""Wall time a team's start may take per follower [s] before the run counts as not started: a follower's
imports, TLS links and join cost ~0.5 CPU s (100 followers under load on 2 cores took over 30 s to
join), so the fixed allowances (60 s, a follower's 30 s) hold up to N ~ 60 and this one beyond."""

STALL_PER_FOLLOWER_S = 0.02
"""The stall timeout's floor per follower [s]: a lockstep step costs the machine ~1 ms of CPU per follower, so
at N = 200 on 2 cores a step takes ~0.1 s and a follower descheduled for 2 s (the default) is not yet a stalled
one (N = 200 under load: stopped at step 74 by the 2 s default); 0.02 N s is some 40 mean steps."""

HELLO_PERIOD_PER_FOLLOWER_S = 0.002
"""A follower's join handshake repeat period per follower in the team [s], and 0.02 s at least: every joining
follower repeats its HELLO and polls its channels four times a period, so at a fixed period the join's CPU
grows with N and, past ~100 followers on 2 cores, leaves the sim server too little to complete their links
(N = 100 at 0.02 s: none joined in 300 s, load average 240; at 0.2 s a 2 s run took 63 s, the join included)."""


@dataclass
class LaunchOptions:
    """How to wire the processes; the defaults are the embedded single-machine ones."""

    stall_timeout_s: float = 2.0
    startup_timeout_s: float = 60.0
    follower_timeout_s: float = 30.0
    grace_s: float = 5.0
    connect: list[str] = field(default_factory=list)
    zenoh_config: str | None = None
    run_id: str | None = None
    listen: str | None = None
    """The sim server's endpoint in the embedded peer mode (default: a free loopback port)."""
    topology: str = "graph"
    """Embedded wiring (one of TOPOLOGIES): ``graph`` (peers linked exactly where the lockstep needs:
    each follower to the server and to its G^f neighbours; the fastest, docs/performance.md),
    ``mesh`` (peers; followers meet through gossip, every pair linked) or ``router`` (a router
    process of the run's own on loopback; every process is its client)."""
    env: dict | None = None
    rerun_dir: str | None = None
    """Every process saves its part of the Rerun recording under this folder's rerun/."""
    rerun_url: str | None = None
    """Every process streams its part to the Rerun viewer at this URL."""
    scheduling: str = "pinned"
    """One of protocol.plumbing.scheduling.SCHEDULING: how the server and the followers ask to be scheduled."""
    insecure: bool = False
    """Open links, no access rules: the explicit way out of the secure default (docs/security.md)."""
    secure_dir: str | None = None
    """Identities to use (``corral secure init``), e.g. those an external router trusts; default: fresh ones per run."""
    auth: str = "tls"
    """How a secure run authenticates its links (protocol.trust.MECHANISMS)."""


class OptionError(ValueError):
    """A combination of launch options that cannot run; the message names the flag."""


def _trust(opt: LaunchOptions, sc, out: Path) -> tuple[list[str], Path | None, str]:
    """The secure run's part of every child's command line (``--secure DIR --auth A``), the folder of
    per-run identities to delete when the run ends (None when there is none), and what summary.json
    says of the run's security.

    Per run: a fresh CA and one identity per role in OUT/identities (0700; keys 0600), the CA's key
    never written. Only paths go on the command line, never a key.
    """
    if opt.insecure:
        return [], None, "insecure (--insecure: open links, no access rules)"
    if opt.zenoh_config:
        return [], None, "as the --zenoh-config file says"
    if opt.auth == "usrpwd" and opt.topology != "router" and not opt.connect:
        raise OptionError("--auth usrpwd needs --topology router or --connect: on a peer link only the listener "
                         "checks a password, so the connecting side could not tell who it hears (docs/security.md)")
    if opt.secure_dir:
        folder, made = Path(opt.secure_dir), None
    elif opt.connect:
        raise OptionError("--connect: an external router trusts the identities it was given; pass them with "
                         "--secure DIR (corral secure init), or run --insecure")
    else:
        from launch.secure import issue_identities
        from protocol.trust import identity_roles

        # an earlier run into the same --out left its certificates (its keys were deleted): never reused
        shutil.rmtree(out / "identities", ignore_errors=True)
        folder = made = issue_identities(out / "identities", identity_roles(sc.team.followers), label=out.name)
    what = "mTLS (certificates per role)" if opt.auth == "tls" else "usrpwd (one user per role)"
    return ["--secure", str(folder), "--auth", opt.auth], made, f"{what} + access rules per role"


def _forget_identities(folder: Path | None) -> None:
    """Delete a run's private keys and passwords once every child is gone (the certificates may stay)."""
    if folder is None:
        return
    for path in list(folder.glob("*.key")) + list(folder.glob("*.password")) + [folder / "users.txt"]:
        path.unlink(missing_ok=True)


class _Child:
    """One child process; its stdout and stderr each pumped by a thread into the log (and the terminal)."""

    def __init__(self, role: str, cmd: list[str], env: dict, log, lock: threading.Lock, progress: ProgressBar,
                 report: Path | None = None):
        self.role = role
        self.report = report
        """Where it writes its end-of-run report (None: it writes none)."""
        self.proc = subprocess.Popen(cmd + (["--report", str(report)] if report else []), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, env=env,
                                     start_new_session=True, text=True, bufsize=1)
        self.pid = self.proc.pid
        self.ready = threading.Event()
        """Set once it printed ``ready`` (the router, when it listens) or ``up:`` (a server or follower)."""
        self.refused: dict | None = None
        """What this process refused, {sender: {kind: {reason: n}}}, from its ``@refused`` line."""
        self.alive_at: float | None = None
        """When it last printed the heartbeat (or anything after it): the launcher's watchdog on the server."""
        self.cpu_mark: int | None = None
        """Its CPU time when a silence began to count (see _server_silence)."""
        self._threads = [threading.Thread(target=self._pump, args=(stream, urgent, log, lock, progress), daemon=True)
                         for stream, urgent in ((self.proc.stdout, False), (self.proc.stderr, True))]
        for t in self._threads:
            t.start()

    def _pump(self, stream, urgent: bool, log, lock, progress: ProgressBar) -> None:
        for line in stream:
            line = line.rstrip("\n")
            if line == wire.HEARTBEAT or self.alive_at is not None:
                self.alive_at = time.monotonic()
                if line == wire.HEARTBEAT:
                    continue
            # the server's progress lines and every @refused line go to the log only
            bar = wire.parse_progress(line) if not urgent and self.role == SERVER_ROLE else None
            refused = None if urgent or bar is not None else wire.parse_refusals(line)
            if bar is not None:
                progress.update(*bar)
            elif refused is not None:
                self.refused = refused
            elif not urgent and line.startswith(("ready", "up:")):
                self.ready.set()
            text = f"[{self.role}] {line}"
            with lock:
                log.write(text + "\n")
                log.flush()
                if bar is None and refused is None and (urgent or not progress.quiet):
                    if progress.drawn:
                        sys.stderr.write("\r\033[K")
                    print(text, file=sys.stderr, flush=True)

    def join_output(self, timeout: float) -> None:
        for t in self._threads:
            t.join(timeout)

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.pid, sig)
            except ProcessLookupError:
                pass


def _refusals(summary: dict, children: list) -> None:
    """Every process's refusals into summary.json by sender (launch.analysis.tampering's two views);
    ``refused`` by receiver is the reports'. The verdict's ``no_refusals`` claim judges them."""
    from launch.analysis.tampering import merge_refusals

    by_receiver = {c.role: c.refused for c in children if c.refused}
    server = summary.pop("server_refused", None)
    if server:
        by_receiver[SERVER_ROLE] = server
    _, summary["refused_from"] = merge_refusals(by_receiver)


def _wait_all(children: list[_Child], deadline: float) -> None:
    for c in children:
        left = deadline - time.monotonic()
        try:
            c.proc.wait(timeout=max(0.0, left))
        except subprocess.TimeoutExpired:
            pass


def _server_silence(server: _Child, opt: LaunchOptions, started: float) -> str | None:
    """Why the sim server counts as stopped or hung, else None: no heartbeat for the stall timeout
    (none since its start within the startup timeout), and either it is stopped (SIGSTOP) or it
    used no CPU over the second half of that silence. A server that is silent but computing (one
    long call holding the interpreter, on a loaded machine) is alive."""
    now = time.monotonic()
    if server.alive_at is None:
        if now - started <= opt.startup_timeout_s:
            return None
        silent, limit = now - started, f"startup timeout {opt.startup_timeout_s:g} s"
    else:
        silent, limit = now - server.alive_at, f"stall timeout {opt.stall_timeout_s:g} s"
        if silent <= opt.stall_timeout_s / 2:
            server.cpu_mark = None
            return None
    state, cpu = _proc_stat(server.pid)
    if server.cpu_mark is None:
        server.cpu_mark = cpu
    if server.alive_at is not None and silent <= opt.stall_timeout_s:
        return None
    stopped = state in ("T", "t")
    if not stopped and cpu is not None and server.cpu_mark is not None and cpu > server.cpu_mark:
        server.alive_at, server.cpu_mark = now, None  # silent but computing: alive
        return None
    return (f"the sim server (pid {server.pid}) gave no sign of life for {silent:.1f} s ({limit})"
            + (": it is stopped (SIGSTOP)" if state == "T" else ": it is stopped by a tracer" if stopped else "")
            + "; the run was stopped")


def _proc_stat(pid: int) -> tuple[str | None, int | None]:
    """Linux: (state letter, CPU time used in clock ticks) of ``pid`` from /proc; (None, None) elsewhere."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return fields[0], int(fields[11]) + int(fields[12])
    except (OSError, IndexError, ValueError):
        return None, None


def _server_summary(out: Path, sc, seed: int, server: _Child | None) -> dict:
    """The sim server's summary.json (final, or its last checkpoint if it died), else one with no
    samples, every metric null with its reason."""
    try:
        summary = json.loads((out / "summary.json").read_text())
        if isinstance(summary, dict):
            if summary.pop("checkpoint_pid", None) is not None:  # it died before its final summary
                summary["error"] = _death(server) + (f" at t = {summary.get('duration_s') or 0:.6g} s (its last "
                                                     "checkpoint: the data up to there is saved)")
            return summary
    except (OSError, ValueError):
        pass
    from launch.analysis.metrics import Recorder

    return Recorder(sc, engine="processes", seed=seed, steps=sc.steps, dt=sc.dt).summary(
        wall_s=0.0, counters={}, status="failed",
        error=(_death(server) + " before its first checkpoint") if server else "no sim server was started")


def _death(server: _Child | None) -> str:
    code = server.proc.returncode if server else None
    how = (f"was killed by {signal.Signals(-code).name}" if code is not None and code < 0
           else f"exited with code {code}")
    return f"the sim server (pid {server.pid if server else '?'}) {how} without its final summary"


def run_processes(sc, *, scenario_arg: str, seed: int, duration: float | None, out: Path, quiet: bool,
                  options: LaunchOptions | None = None, stop=None) -> tuple[int, dict]:
    """Run ``sc`` as 1 + N processes; returns (exit code, summary). Outputs land in ``out``.

    ``stop`` (a protocol.plumbing.lifetime.StopSignals, or None: the caller takes no signals) ends
    the run at the first stop signal: the sim server is asked to stop (SIGTERM) and saves what it has
    (SIGTERM, not SIGINT: one that is still starting, before its handlers, ends quietly).
    """
    opt = options or LaunchOptions()
    n = sc.team.followers
    # N processes start at once and share the machine's cores: the startup and join allowances grow with N
    allowance = max(opt.startup_timeout_s, STARTUP_PER_FOLLOWER_S * n)
    opt = replace(opt, startup_timeout_s=allowance, follower_timeout_s=max(opt.follower_timeout_s, allowance),
                  stall_timeout_s=max(opt.stall_timeout_s, STALL_PER_FOLLOWER_S * n))
    hello_period = max(0.02, HELLO_PERIOD_PER_FOLLOWER_S * n)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").unlink(missing_ok=True)  # an earlier run's: never taken for this one's
    run_id = opt.run_id or new_run_id(sc.name)
    py = sys.executable
    common = ["--scenario", scenario_arg, "--run-id", run_id, "--parent-pid", str(os.getpid())]
    if opt.rerun_dir:
        common += ["--rerun-dir", str(opt.rerun_dir)]
    if opt.rerun_url:
        common += ["--rerun-url", opt.rerun_url]
    if duration is not None:
        common += ["--duration", repr(float(duration))]
    router_cmd = None
    if opt.topology not in TOPOLOGIES:
        raise ValueError(f"topology: {opt.topology!r} is not one of {', '.join(TOPOLOGIES)}")
    if opt.scheduling not in SCHEDULING:
        raise ValueError(f"scheduling: {opt.scheduling!r} is not one of {', '.join(SCHEDULING)}")
    common += ["--scheduling", opt.scheduling]
    trust_args, identities, security = _trust(opt, sc, out)
    common += trust_args
    per_follower: list[list[str]] = [[] for _ in range(n)]
    if opt.zenoh_config:
        net_server = net_follower = ["--zenoh-config", opt.zenoh_config]
    elif opt.connect:
        net_server = net_follower = [a for ep in opt.connect for a in ("--connect", ep)]
    elif opt.topology == "router":
        endpoint = opt.listen or free_loopback_endpoint()
        router_cmd = [py, "-m", "launch.engines.router", "--listen", endpoint, "--parent-pid", str(os.getpid()),
                      *trust_args, "--scenario", scenario_arg, "--run-id", run_id]
        net_server = net_follower = ["--connect", endpoint]
    else:
        endpoint = opt.listen or free_loopback_endpoint()
        net_server, net_follower = ["--listen", endpoint], ["--server", endpoint]
        if opt.topology == "graph":
            # one link per G^f edge, opened by its higher id, plus each follower's link to the server
            net_server, net_follower = net_server + ["--no-gossip"], net_follower + ["--no-gossip"]
            own, peers = graph_endpoints(sc.neighbors)
            per_follower = [["--listen", own[i]] + [a for ep in peers[i] for a in ("--peer", ep)] for i in range(n)]
    # compile the followers' step kernels here, once, into numba's on-disk cache: N followers starting
    # together on a fresh checkout would otherwise each compile them (seconds each), all at once
    from agents.controllers import make_controller

    make_controller(scenario=sc, follower=0)
    base = dict(os.environ if opt.env is None else opt.env, PYTHONUNBUFFERED="1")
    router_env = child_env(base, lockstep=False)
    env = child_env(base, lockstep=True)
    follower_env = env
    if base.get("CORRAL_AOT", "1") == "1":  # the followers load the kernels compiled ahead, without numba (agents.aot)
        from agents.aot import ensure

        follower_env = dict(env, CORRAL_AOT="1") if ensure() else env
    progress = ProgressBar(sc.run.duration_s if duration is None else duration, quiet)
    reports = out / "reports"
    reports.mkdir(exist_ok=True)
    for old in reports.glob("*.json"):  # a report of an earlier run in the same folder is not this run's
        old.unlink()
    lock = threading.Lock()
    children: list[_Child] = []
    interrupted = None  # the stop signal the launcher got, if any
    early_error = None
    server = None
    t_start = time.perf_counter()

    def stop_asked() -> bool:
        return stop is not None and bool(stop.received)

    with open(out / "run.log", "w") as log:
        try:
            if router_cmd is not None:
                children.append(_Child("router", router_cmd, router_env, log, lock, progress))
                deadline = time.monotonic() + opt.startup_timeout_s
                while not children[-1].ready.wait(0.05):
                    if children[-1].proc.poll() is not None or time.monotonic() > deadline or stop_asked():
                        raise RuntimeError("the Zenoh router did not start")
            if not stop_asked():
                children.append(_Child(SERVER_ROLE, [py, "-m", "launch.engines.serve", *common, "--seed", str(seed),
                                                     "--out", str(out), "--stall-timeout", repr(opt.stall_timeout_s),
                                                     "--startup-timeout", repr(opt.startup_timeout_s), *net_server],
                                       env, log, lock, progress, reports / f"{SERVER_ROLE}.json"))
                server = children[-1]
                for i in range(n):
                    children.append(_Child(follower_name(i), [py, "-m", "agents", *common, "--follower",
                                                              follower_name(i), "--timeout",
                                                              repr(opt.follower_timeout_s), "--hello-period",
                                                              repr(hello_period), *net_follower,
                                                              *per_follower[i]],
                                           follower_env, log, lock, progress, reports / f"{follower_name(i)}.json"))
            followers = [c for c in children if c.role not in (SERVER_ROLE, "router")]
            started = time.monotonic()
            # a follower that dies or stalls is the server's to detect (liveliness, stall timeout): it
            # names the follower, saves the run and exits; the launcher follows the server. One that
            # fails before it joins holds no token yet: if the server has not stopped by itself soon
            # after, the launcher stops it (SIGTERM: it saves what it has) and names the follower.
            # The server itself is watched by its heartbeat; a stop signal is passed on to it.
            lost = None
            kill_at = None  # a silent server was told to stop; past this it is killed
            while server is not None and server.proc.poll() is None:
                if stop_asked() and interrupted is None:
                    interrupted = stop.first
                    server.signal(signal.SIGTERM)
                if lost is None:
                    dead = next((c for c in followers if c.proc.poll() not in (None, 0)), None)
                    if dead is not None:
                        lost = (dead, time.monotonic() + opt.stall_timeout_s + 1.0)
                elif not server.ready.is_set():
                    # a follower can start (and refuse: a duplicate run id) before the server is up, which
                    # then says why itself: the grace counts from the server's start
                    lost = (lost[0], time.monotonic() + opt.stall_timeout_s + 1.0)
                elif early_error is None and time.monotonic() > lost[1]:
                    early_error = (f"follower {lost[0].role} exited with code {lost[0].proc.returncode} "
                                   f"before the run ended (its output is in run.log)")
                    server.signal(signal.SIGTERM)
                if kill_at is None and (silence := _server_silence(server, opt, started)) is not None:
                    early_error = early_error or silence
                    server.signal(signal.SIGTERM)
                    server.signal(signal.SIGCONT)  # a stopped server takes the SIGTERM and saves what it has
                    kill_at = time.monotonic() + opt.grace_s
                elif kill_at is not None and time.monotonic() > kill_at:
                    server.signal(signal.SIGKILL)
                time.sleep(0.02)
            # the followers leave when the server's token goes; give them a moment, then make sure
            _wait_all(followers, time.monotonic() + opt.grace_s)
        except RuntimeError as err:
            early_error = str(err)
        finally:
            for c in children:
                c.signal(signal.SIGTERM)
                c.signal(signal.SIGCONT)
            _wait_all(children, time.monotonic() + 1.0)
            for c in children:
                c.signal(signal.SIGKILL)
            for c in children:
                c.proc.wait()
                c.join_output(1.0)
            progress.close()
            _forget_identities(identities)
    wall = time.perf_counter() - t_start
    codes = {c.role: c.proc.returncode for c in children if c.role != "router"}
    summary_path = out / "summary.json"
    summary = _server_summary(out, sc, seed, server)
    if interrupted is None and stop_asked():
        interrupted = stop.first
    if interrupted is not None:
        summary["error"] = (f"interrupted: the launcher got {interrupted}"
                            + (f"; the sim server: {summary['error']}" if summary.get("error") else ""))
    elif early_error is not None:
        summary["error"] = early_error
    summary["processes"] = {c.role: c.pid for c in children}
    summary["exit_codes"] = codes
    got, summary["report_errors"] = read_reports({c.role: c.report for c in children if c.report is not None})
    summary["peak_rss_mib"] = {role: r.peak_rss_mib for role, r in got.items()}
    summary["follower_cpu_s"] = {role: r.loop_cpu_s for role, r in got.items()
                                 if role != SERVER_ROLE and r.loop_cpu_s is not None}
    summary["follower_stage_cpu_us"] = {role: r.stage_cpu_us for role, r in got.items()
                                        if role != SERVER_ROLE and r.stage_cpu_us is not None}
    summary["refused"] = {role: r.refused for role, r in got.items()}
    summary["process_errors"] = {role: r.error for role, r in got.items() if r.error}
    summary["topology"] = "config" if opt.zenoh_config else "router (external)" if opt.connect else opt.topology
    summary["launcher_wall_s"] = wall
    summary["run_id"] = run_id
    summary["security"] = security
    bad = {r: c for r, c in codes.items() if c != 0}
    if bad and summary.get("error") is None:
        summary["error"] = "process(es) failed: " + ", ".join(f"{r} exit {c}" for r, c in bad.items())
    _refusals(summary, children)
    apply_verdict(summary, sc)
    from launch.analysis.tampering import tampering

    named = tampering(summary)
    if named:
        summary["tampering"] = named
    write_json_atomic(summary_path, summary)
    return exit_code(summary["status"]), summary
