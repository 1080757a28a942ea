"""Make ``docs/recording.png``: the sample log's recording open in the rerun web viewer.

Run on purpose (not a test), from the repository root::

    apt-get install -y chromium          # Debian's browser (Playwright's own download is not used)
    python3 -m pip install -e . playwright
    python3 docs/screenshot.py [--wait 30] [--out docs/recording.png]

It replays ``sample_logs/paper_exp2.mcap`` with ``insreplay --smooth -o``, serves the recording on
loopback with ``rerun --serve-web`` (with a temporary HOME, so nothing is written to the real
one), opens it in headless Chromium through the software rasterizer, waits for the WebAssembly
viewer to load, and takes the screenshot. The map view has no tiles offline: only the tracks.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_logs" / "paper_exp2.mcap"
WEB_PORT, GRPC_PORT = 9091, 9876
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--no-first-run",
]


def _wait_for(url: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(url, timeout=1).read(16)
            return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError(f"the rerun web viewer did not answer at {url}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--wait", type=float, default=30.0, help="seconds for the viewer to load")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "recording.png")
    args = parser.parse_args()
    chromium = shutil.which("chromium")
    if chromium is None:
        print("screenshot: needs Debian's chromium (apt-get install -y chromium)", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="insreplay-shot-") as tmp:
        rrd = Path(tmp) / "paper_exp2.rrd"
        subprocess.run(["insreplay", str(SAMPLE), "--smooth", "-o", str(rrd)], check=True, cwd=ROOT)
        env = dict(os.environ, HOME=tmp)
        server = subprocess.Popen(
            [
                "rerun",
                str(rrd),
                "--serve-web",
                "--web-viewer-port",
                str(WEB_PORT),
                "--port",
                str(GRPC_PORT),
                "--renderer",
                "webgl",
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        try:
            _wait_for(f"http://127.0.0.1:{WEB_PORT}/", 30.0)
            url = (
                f"http://127.0.0.1:{WEB_PORT}/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A{GRPC_PORT}"
                "%2Fproxy&renderer=webgl"
            )
            with sync_playwright() as p:
                browser = p.chromium.launch(
                    executable_path=chromium, headless=True, args=CHROMIUM_ARGS
                )
                page = browser.new_page(viewport={"width": 1600, "height": 1000})
                page.goto(url, wait_until="load", timeout=60_000)
                time.sleep(args.wait)
                page.screenshot(path=str(args.out))
                browser.close()
        finally:
            os.killpg(server.pid, signal.SIGTERM)
            server.wait(timeout=10)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
