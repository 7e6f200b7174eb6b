"""Screenshot a recording as the rerun web viewer shows it, under headless Chromium: to check a recording's
blueprint by eye without a display. Not part of CI.

    .venv/bin/python scripts/screenshot_rrd.py runs/fixed/aqrr.rrd out.png [--size 1600x1000] [--wait 60]

Prerequisites, installed by hand (this script installs nothing): Debian's Chromium (``apt-get install -y
chromium``), ``ip`` (iproute2) and ``unshare`` (util-linux), root for the network namespace, and the
project's .venv (the rerun CLI). Only the standard library is used besides.

It re-runs itself inside a fresh network namespace with only loopback up (``unshare -n``), so neither the
viewer's servers (``rerun --serve-web --bind 127.0.0.1``) nor the browser can reach, or be reached from,
another host. Chromium renders WebGL in software (SwiftShader through ANGLE). The shot is taken through the
DevTools protocol over a pipe, after ``--wait`` seconds of real time and then once the page stops changing:
``--screenshot`` with ``--virtual-time-budget`` fires before the viewer's WebAssembly has loaded the file.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WEB_PORT, GRPC_PORT = 9090, 9876  # free in a namespace of our own
INSIDE = "AQRR_SCREENSHOT_INSIDE"


def _args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("rrd", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--size", default="1600x1000", help="browser window WIDTHxHEIGHT (default 1600x1000)")
    p.add_argument("--wait", type=float, default=60.0, help="seconds from page load to the first shot (60)")
    p.add_argument(
        "--settle", type=float, default=180.0, help="at most this long more for the page to settle"
    )
    p.add_argument("--verbose", action="store_true", help="print the page's console messages")
    p.add_argument("--rerun", default=str(ROOT / ".venv/bin/rerun"))
    p.add_argument("--chromium", default="chromium")
    return p.parse_args(argv)


class DevTools:
    """The DevTools protocol over --remote-debugging-pipe: JSON messages, each ended by a NUL byte."""

    def __init__(self, proc: subprocess.Popen, to_browser: int, from_browser: int):
        self.proc, self.w, self.r = proc, os.fdopen(to_browser, "wb"), os.fdopen(from_browser, "rb")
        self.next_id, self.buf = 0, b""
        self.events: list[dict] = []  # what the page reported meanwhile (console messages, for --verbose)

    def call(self, method: str, session: str | None = None, **params) -> dict:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        self.w.write(json.dumps(msg).encode() + b"\0")
        self.w.flush()
        while True:
            while b"\0" not in self.buf:
                chunk = os.read(self.r.fileno(), 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed the DevTools pipe")
                self.buf += chunk
            raw, self.buf = self.buf.split(b"\0", 1)
            reply = json.loads(raw)
            if "method" in reply:
                self.events.append(reply)
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})


def _start_viewer(rerun: str, rrd: Path, log: Path) -> subprocess.Popen:
    subprocess.run([rerun, "analytics", "disable"], capture_output=True)
    cmd = [rerun, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(WEB_PORT)]
    cmd += ["--port", str(GRPC_PORT), str(rrd)]
    # Its own process group: .venv/bin/rerun is a wrapper that starts the viewer binary as its child, and both
    # must end with the shot.
    viewer = subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT, start_new_session=True)
    for _ in range(200):
        if "Hosting a web-viewer" in log.read_text() or viewer.poll() is not None:
            break
        time.sleep(0.1)
    if viewer.poll() is not None or "Hosting a web-viewer" not in log.read_text():
        _stop(viewer)
        sys.exit(f"the rerun web viewer did not start:\n{log.read_text()}")
    return viewer


def _stop(proc: subprocess.Popen) -> None:
    """End a process started in a session of its own, with all it started."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    proc.wait()


def _viewer_url(log: Path) -> str:
    """The address the viewer prints ("connect at http://...?url=..."), its data source included. The data
    source it names is on "localhost", which in the namespace resolves to ::1 first, where nothing listens."""
    line = next(ln for ln in log.read_text().splitlines() if "Hosting a web-viewer" in ln)
    return line.rsplit("connect at ", 1)[-1].strip().replace("localhost", "127.0.0.1")


def _start_chromium(chromium: str, size: str, profile: Path) -> DevTools:
    # Chromium reads commands on fd 3 and writes replies on fd 4 (set up after fork; pass_fds keeps them).
    cmd_r, cmd_w = os.pipe()
    rep_r, rep_w = os.pipe()
    w, h = size.split("x")
    flags = [
        "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
        "--disable-default-apps", "--hide-scrollbars", f"--user-data-dir={profile}", f"--window-size={w},{h}",
        "--remote-debugging-pipe", "about:blank",
    ]  # fmt: skip

    def fds():
        os.dup2(cmd_r, 3)
        os.dup2(rep_w, 4)

    # /usr/bin/chromium is a wrapper script too: its own process group, ended whole (_stop).
    proc = subprocess.Popen(
        [chromium, *flags],
        preexec_fn=fds,
        pass_fds=(3, 4),
        stdout=subprocess.DEVNULL,
        stderr=2,
        start_new_session=True,
    )
    os.close(cmd_r)
    os.close(rep_w)
    return DevTools(proc, cmd_w, rep_r)


def _print_console(events: list[dict]) -> None:
    for e in events:
        if e["method"] == "Runtime.consoleAPICalled":
            print(" ".join(str(x.get("value", x.get("description", ""))) for x in e["params"]["args"]))
        elif e["method"] == "Runtime.exceptionThrown":
            print("exception:", e["params"]["exceptionDetails"].get("text"))


def _settled_shot(browser: DevTools, session: str, a: argparse.Namespace) -> bytes:
    """A shot once two in a row, 10 s apart, are the same: the viewer streams a file in for a while (longer
    with a software rasterizer on a busy machine), and a shot taken meanwhile shows a half-filled plot. The
    first --wait seconds are not watched: the welcome screen stands still while the viewer waits for data."""
    time.sleep(a.wait)
    shot, deadline = b"", time.monotonic() + a.settle
    while True:
        previous = shot
        shot = base64.b64decode(browser.call("Page.captureScreenshot", session, format="png")["data"])
        if shot == previous or time.monotonic() > deadline:
            return shot
        time.sleep(10)


def shoot(a: argparse.Namespace) -> None:
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        viewer = _start_viewer(a.rerun, a.rrd.resolve(), work / "rerun.log")
        browser = None
        try:
            browser = _start_chromium(a.chromium, a.size, work / "profile")
            target = browser.call("Target.createTarget", url="about:blank")["targetId"]
            session = browser.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
            w, h = (int(x) for x in a.size.split("x"))
            browser.call("Emulation.setDeviceMetricsOverride", session, width=w, height=h,
                         deviceScaleFactor=1, mobile=False)  # fmt: skip
            browser.call("Runtime.enable", session)
            browser.call("Page.navigate", session, url=_viewer_url(work / "rerun.log"))
            png = _settled_shot(browser, session, a)
            if a.verbose:
                _print_console(browser.events)
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_bytes(png)
        finally:
            if browser is not None:
                _stop(browser.proc)
            _stop(viewer)


def main(argv=None) -> None:
    a = _args(argv)
    if not a.rrd.is_file():
        sys.exit(f"no such recording: {a.rrd}")
    if shutil.which(a.chromium) is None:
        sys.exit("needs Chromium: apt-get install -y chromium")
    if os.environ.get(INSIDE):
        shoot(a)
        return
    # Re-run inside a network namespace of our own, with only loopback.
    cmd = ["unshare", "-n", sys.executable, __file__, *(argv if argv is not None else sys.argv[1:])]
    sys.exit(subprocess.run(cmd, env={**os.environ, INSIDE: "1"}).returncode)


if __name__ == "__main__":
    main()
