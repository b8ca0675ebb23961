"""Screenshot a recording in Rerun's web viewer, in headless Chromium: the picture in docs/replay.md.

    python tools/replay_screenshot.py [RUN.rrd] [--out docs/img/replay.png]

With no recording it first makes one (`vpm run --inprocess`, paper-ugv, 500 ticks). It serves the
recording with `rerun --serve-web` on 127.0.0.1 only, opens the viewer in Chromium (Debian's
`chromium` package; WebGL2 through SwiftShader, no GPU needed) and saves what the page shows once
the recording has loaded. Nothing leaves the machine: Chromium's background networking is off.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import quote

from comms.session import free_port, wait_listening

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",  # as root
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--hide-scrollbars",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def _wait_port(port: int, timeout: float) -> None:
    if not wait_listening(port, timeout):
        raise SystemExit(f"the viewer's server did not come up on port {port}")


def _holding_page(web_port: int, recording: Path, hold_s: float) -> ThreadingHTTPServer:
    """Serves the recording as a file, and a page with the viewer (on `web_port`, opening that
    file) in a full-window frame and an image that arrives only after `hold_s`: headless
    Chromium shoots when the page has loaded, and the viewer needs that long, in real time, to
    compile and draw (a virtual-time budget does not wait for it). The viewer reads a file over
    HTTP whole and fast; streamed through `--serve-web`'s gRPC proxy a loaded machine took
    minutes for a 500-tick recording."""
    data = recording.read_bytes()

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (the stdlib's name)
            if self.path == "/hold":
                time.sleep(hold_s)
                body, kind = b"GIF89a\x01\x00\x01\x00\x00\x00\x00;", "image/gif"
            elif self.path == "/run.rrd":
                body, kind = data, "application/octet-stream"
            else:
                source = quote(f"http://127.0.0.1:{self.server.server_port}/run.rrd", safe="")
                body = (
                    "<!doctype html><html><body style='margin:0;overflow:hidden'>"
                    f"<iframe src='http://127.0.0.1:{web_port}/?url={source}' "
                    "style='border:0;width:100vw;height:100vh'></iframe>"
                    "<img src='/hold' style='position:absolute;width:1px;height:1px'>"
                    "</body></html>"
                ).encode()
                kind = "text/html"
            self.send_response(200)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Access-Control-Allow-Origin", "*")  # the viewer's own origin
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def _make_recording(folder: Path) -> Path:
    vpm = Path(sys.executable).with_name("vpm")
    command = [str(vpm)] if vpm.exists() else [sys.executable, "-m", "deploy.cli"]
    out = folder / "run"
    subprocess.run([*command, "run", "--inprocess", "--no-progress", "--out", str(out)],
                   check=True, cwd=ROOT)  # fmt: skip
    return out / "run.rrd"


def screenshot(recording: Path, out: Path, size: str = "1600,1000", hold_s: float = 30.0) -> None:
    rerun = Path(sys.executable).with_name("rerun")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("needs Chromium: apt-get install chromium")
    web, grpc = free_port(), free_port()
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    server = subprocess.Popen(  # the web viewer's own files (its gRPC proxy stays idle)
        [str(rerun), "--serve-web", "--bind", "127.0.0.1",
         "--web-viewer-port", str(web), "--port", str(grpc)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        _wait_port(web, 60)
        _wait_port(grpc, 60)
        # A page not drawn yet comes out as one flat colour, a few kB of PNG; a drawn one is a
        # hundred kB or more. On a busy machine the viewer may need longer: try again.
        for attempt in range(1, 4):
            holding = _holding_page(web, recording, hold_s * attempt)
            try:
                with tempfile.TemporaryDirectory(prefix="vpm-chromium-") as profile:
                    subprocess.run(
                        [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                         f"--window-size={size}", f"--screenshot={out.resolve()}",
                         f"http://127.0.0.1:{holding.server_port}/"],
                        check=True, timeout=hold_s * attempt + 120,
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                    )  # fmt: skip
            finally:
                holding.shutdown()
            if out.stat().st_size > 50_000:
                return
            print(f"attempt {attempt}: the viewer had not drawn yet", file=sys.stderr)
        raise SystemExit("the viewer never drew the recording")
    finally:  # the rerun script runs the server as a child of its own: stop the whole group
        with contextlib.suppress(ProcessLookupError):
            os.killpg(server.pid, signal.SIGKILL)
        server.wait(10)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("recording", nargs="?", type=Path, help="default: make a paper-ugv run")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "replay.png")
    parser.add_argument("--size", default="1600,1000", help="window WIDTH,HEIGHT in pixels")
    args = parser.parse_args()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="vpm-shot-") as tmp:
        recording = args.recording or _make_recording(Path(tmp))
        screenshot(recording, args.out, args.size)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
