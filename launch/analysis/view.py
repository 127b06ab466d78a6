"""``corral view OUT``: a run's recording in Rerun's web viewer, and screenshots of it from headless Chromium.

    corral view OUT                      # serve OUT/recording.rrd on 127.0.0.1; open the printed URL
    corral view OUT --screenshot DIR     # DIR/default.png (the layout as it opens) and DIR/tab<k>-<name>.png

The web viewer is the one inside the rerun-sdk wheel's CLI (``rerun --serve-web``: no download), bound
to 127.0.0.1 like its gRPC proxy. Screenshots come from Debian's Chromium (``apt-get install -y
chromium``), headless with a software rasterizer, driven over the DevTools protocol on a pipe
(``--remote-debugging-pipe``: no port, no extra package). The data has loaded when the viewer app
has started and the page has stopped changing (``settle`` equal frames in a row). Each tab is then
shown by sending the viewer the run's blueprint with that tab active, as a live run would (no
clicks at guessed coordinates).

Exit codes: 0 done, 2 a missing or unreadable run folder or browser (one line naming it), 3 the
viewer did not settle in time.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import quote

import rerun as rr
from rerun.chunk import RrdReader

from launch.analysis.figures import RunFilesError
from launch.analysis.report import run_scenario
from protocol.plumbing.lifetime import die_with_parent
from protocol.plumbing.ports import free_loopback_endpoint
from protocol.plumbing.rerun_log import blueprint, rerun_binary, tab_names
from protocol.recording import APP_ID

__all__ = ["main", "screenshots", "serve", "Chromium", "CHROMIUM_FLAGS"]

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-breakpad", "--use-angle=swiftshader", "--enable-unsafe-swiftshader")
"""Headless on a machine with no GPU and no outside network: the viewer renders with WebGL on
SwiftShader; without the networking flags Chromium's own connections are refused many at a time."""


class ViewError(RuntimeError):
    """The viewer or the browser could not be started, or did not settle."""


# ---- the viewer ------------------------------------------------------------------------
def _free_port() -> int:
    return int(free_loopback_endpoint().rsplit(":", 1)[1])


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ViewError(f"rerun --serve-web exited with {proc.returncode} before listening on 127.0.0.1:{port}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.2)
    raise ViewError(f"rerun --serve-web: nothing listening on 127.0.0.1:{port} after {timeout_s:g} s")


def serve(files: list[Path], *, log=None, timeout_s: float = 30.0) -> tuple[subprocess.Popen, str, str]:
    """Start ``rerun --serve-web`` on ``files``, bound to 127.0.0.1.

    Returns (the process, the viewer's page URL, its gRPC proxy URL). The caller ends the process."""
    web, grpc = _free_port(), _free_port()
    cmd = [str(rerun_binary()), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web),
           "--port", str(grpc), *map(str, files)]
    proc = subprocess.Popen(cmd, env={**os.environ, "CI": "1"}, stdout=log or subprocess.DEVNULL,
                            stderr=subprocess.STDOUT if log else subprocess.DEVNULL, preexec_fn=die_with_parent)
    try:
        _wait_listening(web, proc, timeout_s)
    except ViewError:
        _stop(proc)
        raise
    proxy = f"rerun+http://127.0.0.1:{grpc}/proxy"
    return proc, f"http://127.0.0.1:{web}/?url={quote(proxy, safe='')}&persist=0", proxy


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ---- the browser -----------------------------------------------------------------------
class Chromium:
    """Headless Chromium driven over the DevTools protocol on a pipe (fds 3 and 4 of the child).

    Messages are JSON objects ended by a NUL byte; one page target, attached flat."""

    def __init__(self, *, width: int, height: int, executable: str = "chromium"):
        exe = shutil.which(executable)
        if exe is None:
            raise FileNotFoundError(f"{executable} not found: install Debian's package (apt-get install -y chromium)")
        self.profile = tempfile.mkdtemp(prefix="corral-chromium-")
        to_child, from_child = os.pipe(), os.pipe()
        child_in, child_out = to_child[0], from_child[1]

        def pipes() -> None:  # in the child: its fd 3 reads our commands, its fd 4 carries the answers
            a, b = os.dup(child_in), os.dup(child_out)
            os.dup2(a, 3)
            os.dup2(b, 4)
            die_with_parent()

        self.proc = subprocess.Popen(
            [exe, *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}", "--remote-debugging-pipe",
             f"--window-size={width},{height}", "about:blank"],
            preexec_fn=pipes, close_fds=False, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        os.close(child_in)
        os.close(child_out)
        self._w = os.fdopen(to_child[1], "wb", buffering=0)
        self._r = os.fdopen(from_child[0], "rb", buffering=0)
        self._buf = b""
        self._id = 0
        try:
            pages = [t for t in self.call("Target.getTargets")["targetInfos"] if t["type"] == "page"]
            self.session = self.call("Target.attachToTarget", targetId=pages[0]["targetId"], flatten=True)["sessionId"]
            self.call("Page.enable", page=True)
            self.call("Emulation.setDeviceMetricsOverride", page=True, width=width, height=height,
                      deviceScaleFactor=1, mobile=False)
        except (OSError, EOFError, IndexError, KeyError) as err:
            self.close()
            raise ViewError(f"{exe} did not answer on its DevTools pipe ({type(err).__name__}: {err})") from err

    def call(self, method: str, *, page: bool = False, **params):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if page:
            msg["sessionId"] = self.session
        self._w.write(json.dumps(msg).encode() + b"\0")
        while True:  # events in between are not needed: skip them
            while b"\0" not in self._buf:
                chunk = self._r.read(1 << 16)
                if not chunk:
                    raise EOFError("the browser closed its DevTools pipe")
                self._buf += chunk
            raw, self._buf = self._buf.split(b"\0", 1)
            answer = json.loads(raw)
            if answer.get("id") == self._id:
                if "error" in answer:
                    raise ViewError(f"{method}: {answer['error'].get('message', answer['error'])}")
                return answer["result"]

    def navigate(self, url: str) -> None:
        self.call("Page.navigate", page=True, url=url)

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", page=True, expression=expression, returnByValue=True)["result"].get("value")

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", page=True, format="png")["data"])

    def close(self) -> None:
        for f in (getattr(self, "_w", None), getattr(self, "_r", None)):
            if f is not None:
                f.close()
        _stop(self.proc)
        shutil.rmtree(self.profile, ignore_errors=True)


def settle(browser: Chromium, *, timeout_s: float, poll_s: float = 1.0, settle: int = 3) -> bytes:
    """The page's screenshot once the viewer app has started and ``settle`` frames in a row are equal."""
    deadline = time.monotonic() + timeout_s
    last, same = None, 0
    while time.monotonic() < deadline:
        time.sleep(poll_s)
        if not browser.evaluate("Boolean(window._handle)"):
            continue  # the wasm bundle is still loading: its progress page may look still
        if browser.evaluate("window._handle.has_panicked()"):
            raise ViewError("the Rerun web viewer crashed: " + str(browser.evaluate("window._handle.panic_message()")))
        png = browser.screenshot()
        same = same + 1 if png == last else 1
        last = png
        if same >= settle:
            return png
    raise ViewError(f"the viewer did not settle within {timeout_s:g} s")


# ---- the command -----------------------------------------------------------------------
def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def _show_blueprint(grpc_url: str, recording_id: str, bp) -> None:
    """Make ``bp`` the viewer's active blueprint for the recording, as a live SDK would."""
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id, send_properties=False)
    rec.connect_grpc(grpc_url)
    rec.send_blueprint(bp, make_active=True, make_default=False)
    rec.flush()
    rec.disconnect()


def screenshots(out: Path, shots: Path, *, width: int = 1600, height: int = 1000, timeout_s: float = 300.0,
                tabs: bool = True, progress=print) -> list[Path]:
    """PNGs of OUT/recording.rrd in the web viewer: the default layout, then (``tabs``) every tab of the blueprint.

    The recording is loaded once; each tab is then shown by sending the viewer the recording's
    blueprint with that tab active (over the same gRPC proxy a live run streams to)."""
    recording = Path(out) / "recording.rrd"
    if not recording.is_file():
        raise FileNotFoundError(f"{recording}: no recording (corral run --rerun save writes it)")
    sc = run_scenario(out)
    recording_id = RrdReader(recording).recordings()[0].recording_id
    shots = Path(shots)
    shots.mkdir(parents=True, exist_ok=True)
    plan = [("default", None)] + [(f"tab{k}-{_slug(name)}", k) for k, name in enumerate(tab_names(sc)) if tabs]
    written = []
    with open(shots / "viewer.log", "wb") as log:
        viewer, url, grpc_url = serve([recording], log=log)
        browser = None
        try:
            browser = Chromium(width=width, height=height)
            browser.navigate(url)
            for stem, tab in plan:
                t0 = time.monotonic()
                if tab is not None:
                    _show_blueprint(grpc_url, recording_id, blueprint(sc, active_tab=tab))
                path = shots / f"{stem}.png"
                path.write_bytes(settle(browser, timeout_s=timeout_s))
                written.append(path)
                progress(f"wrote {path} ({time.monotonic() - t0:.0f} s)")
        finally:
            if browser is not None:
                browser.close()
            _stop(viewer)
    (shots / "viewer.log").unlink()
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="corral view", description="A run's recording in Rerun's web viewer.")
    ap.add_argument("out", type=Path, help="a run folder holding recording.rrd")
    ap.add_argument("--screenshot", type=Path, default=None, metavar="DIR",
                    help="write PNGs of the default layout and of each tab into DIR (headless Chromium), then exit")
    ap.add_argument("--size", default="1600x1000", metavar="WxH", help="the browser window for screenshots [px]")
    ap.add_argument("--timeout", type=float, default=180.0, help="per screenshot: give up after this long [s]")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    size = re.fullmatch(r"(\d{2,5})x(\d{2,5})", args.size)
    if size is None:
        print(f"corral view: --size {args.size!r}: expected WIDTHxHEIGHT in pixels, e.g. 1600x1000", file=sys.stderr)
        return 2
    try:
        if args.screenshot is not None:
            screenshots(args.out, args.screenshot, width=int(size[1]), height=int(size[2]), timeout_s=args.timeout)
            return 0
        recording = args.out / "recording.rrd"
        if not recording.is_file():
            raise FileNotFoundError(f"{recording}: no recording (corral run --rerun save writes it)")
        viewer, url, _ = serve([recording])
    except (FileNotFoundError, RunFilesError) as err:
        print(f"corral view: {err}", file=sys.stderr)
        return 2
    except ViewError as err:
        print(f"corral view: {err}", file=sys.stderr)
        return 3
    print(f"viewer: {url}  (Ctrl-C stops it)", flush=True)
    try:
        viewer.wait()
    except KeyboardInterrupt:
        pass
    finally:
        _stop(viewer)
    return 0


if __name__ == "__main__":
    sys.exit(main())
