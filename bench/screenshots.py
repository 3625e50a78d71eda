"""Screenshots of Rerun's web viewer on an .rrd, without a display or a GPU (docs/viewer.md).

    python bench/screenshots.py runs/paper/run.rrd docs/img/viewer-paper.png [--at 12.5] [--wait 40]

Serves the file with the rerun-sdk wheel's viewer (``rerun --serve-web`` on free loopback
ports), opens it in Debian's headless Chromium with software WebGL (SwiftShader,
``&renderer=webgl``) and a fresh profile, waits until the page has settled (the viewer's console
says it streams the file, two captures ``SETTLE_S`` apart are alike and the time panel's bar is
drawn; at most ``--wait``), optionally moves the
time cursor to ``--at`` seconds of sim time (a click on the collapsed time panel's bar at that
fraction of the recording: ``--duration`` gives the recording's length), and captures the page
through the DevTools protocol (``Page.captureScreenshot``). Needs ``apt-get install chromium``;
not used by the tests. Telemetry is off (RERUN_TELEMETRY=0).
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import struct
import sys
import tempfile
import time
import urllib.parse
import urllib.request
import zlib
from pathlib import Path

import websockets

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-component-update",
                  "--disable-sync", "--no-first-run", "--hide-scrollbars", "--mute-audio")
# The collapsed time panel's play bar: where its time line starts and ends, and its height
# [px from the page's left / bottom] (measured on the 0.41 web viewer at 1920 x 1080)
TIMEBAR_X = (264, 1900)
TIMEBAR_FROM_BOTTOM = 16
SETTLE_S = 30.0  # [s]
STREAMING = "Streaming messages from gRPC endpoint"  # the web viewer's console, once it loads the file
LOAD_S = 300.0  # the page can stand still while it loads: settled only this long after streaming began [s]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_group(proc: subprocess.Popen) -> None:
    """SIGTERM to ``proc``'s process group (its own session), SIGKILL after 10 s."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(10)
            return
        except subprocess.TimeoutExpired:
            continue


def wait_http(url: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=1.0):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def row_pixels(png: bytes) -> list[tuple[int, ...]]:
    """The pixels of a one-row, 8-bit RGB(A) PNG (as Chromium's captures are), without an image library."""
    pos, idat, width, channels = 8, b"", 0, 0
    while pos < len(png):
        length, kind = struct.unpack(">I4s", png[pos:pos + 8])
        data = png[pos + 8:pos + 8 + length]
        if kind == b"IHDR":
            width, _, depth, color = struct.unpack(">IIBB", data[:10])
            if depth != 8 or color not in (2, 6):
                raise ValueError(f"not an 8-bit RGB(A) PNG (depth {depth}, colour type {color})")
            channels = 3 if color == 2 else 4
        elif kind == b"IDAT":
            idat += data
        pos += 12 + length
    raw = zlib.decompress(idat)
    kind, row = raw[0], bytearray(raw[1:1 + width * channels])
    if kind in (1, 3, 4):  # Sub, Average, Paeth on the first row: from the pixel to the left
        for i in range(channels, len(row)):
            row[i] = (row[i] + (row[i - channels] // 2 if kind == 3 else row[i - channels])) & 0xFF
    return [tuple(row[i:i + channels]) for i in range(0, len(row), channels)]


async def timebar_drawn(call, height: int) -> bool:
    """Whether the collapsed time panel's bar is drawn (the recording's time range is known):
    most of its row dark. A page still loading has no time panel yet."""
    clip = dict(x=TIMEBAR_X[0], y=height - TIMEBAR_FROM_BOTTOM, width=TIMEBAR_X[1] - TIMEBAR_X[0], height=1, scale=1)
    shot = await call("Page.captureScreenshot", format="png", clip=clip)
    pixels = row_pixels(base64.b64decode(shot["data"]))
    return sum(sum(p[:3]) < 300 for p in pixels) > 0.5 * len(pixels)


class Page:
    """The browser's page through the DevTools protocol: ``await call(method, **params)``;
    ``streaming`` holds when (time.monotonic()) the viewer's console said it streams a recording."""

    def __init__(self, ws):
        self.ws = ws
        self.streaming: list[float] = []
        self._ids = iter(range(1, 1 << 30))

    async def call(self, method: str, **params):
        n = next(self._ids)
        await self.ws.send(json.dumps({"id": n, "method": method, "params": params}))
        while True:
            reply = json.loads(await self.ws.recv())
            if not self.streaming and reply.get("method") == "Runtime.consoleAPICalled" and \
                    STREAMING in json.dumps(reply["params"]["args"]):
                self.streaming.append(time.monotonic())
            if reply.get("id") == n:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})


@contextlib.asynccontextmanager
async def open_page(debug_port: int, width: int, height: int):
    """The browser's (blank) page at ``width`` x ``height``, its console heard (a Page)."""
    with urllib.request.urlopen(f"http://127.0.0.1:{debug_port}/json/list") as r:
        target = next(t for t in json.load(r) if t["type"] == "page")
    # no keepalive pings: a loaded browser answers them too late and the connection would be closed
    async with websockets.connect(target["webSocketDebuggerUrl"], max_size=None, ping_interval=None) as ws:
        page = Page(ws)
        await page.call("Runtime.enable")
        await page.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                        mobile=False)
        yield page


async def capture(debug_port: int, url: str, out: Path, wait_s: float, width: int, height: int,
                  at_fraction: float | None, load_s: float = LOAD_S) -> None:
    async with open_page(debug_port, width, height) as page:
        call, streaming = page.call, page.streaming
        await call("Page.navigate", url=url)
        # the page has settled when the viewer streams the recording (its console says so) and
        # two captures SETTLE_S apart are the same
        started, last = time.monotonic(), None
        while time.monotonic() - started < wait_s:
            await asyncio.sleep(SETTLE_S)
            shot = (await call("Page.captureScreenshot", format="png"))["data"]
            if shot == last and streaming and time.monotonic() - streaming[0] > load_s \
                    and await timebar_drawn(call, height):
                break
            last = shot
        if at_fraction is not None:  # click on the time bar, then let the views redraw
            x = TIMEBAR_X[0] + at_fraction * (TIMEBAR_X[1] - TIMEBAR_X[0])
            y = height - TIMEBAR_FROM_BOTTOM
            for kind in ("mousePressed", "mouseReleased"):
                await call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)
            await call("Input.dispatchMouseEvent", type="mouseMoved", x=width / 2, y=5)
            await asyncio.sleep(wait_s / 3)
        shot = await call("Page.captureScreenshot", format="png")
        out.write_bytes(base64.b64decode(shot["data"]))


@contextlib.contextmanager
def browser(chromium: str, width: int, height: int, *sources: str):
    """The web viewer (``rerun --serve-web`` on ``sources``: files, or none for its gRPC proxy)
    and headless Chromium on a fresh profile, on free loopback ports; yields the ports (web page,
    the viewer's gRPC server or proxy, DevTools) and stops both, with their children, after."""
    env = dict(os.environ, RERUN_TELEMETRY="0", TELEMETRY_ENABLED="false")
    web, grpc, debug = free_port(), free_port(), free_port()
    procs = []
    with tempfile.TemporaryDirectory(prefix="rerun-shot-") as profile:
        try:
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "rerun", "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web),
                 "--port", str(grpc), *sources], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True))  # its own group: `python -m rerun` runs the viewer as a child
            wait_http(f"http://127.0.0.1:{web}/", 60.0)
            procs.append(subprocess.Popen(
                [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--remote-debugging-port={debug}",
                 f"--window-size={width},{height}", "about:blank"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
            wait_http(f"http://127.0.0.1:{debug}/json/version", 30.0)
            yield web, grpc, debug
        finally:
            for proc in reversed(procs):  # each with its children, by its process group
                stop_group(proc)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rrd")
    parser.add_argument("png")
    parser.add_argument("--at", type=float, help="move the time cursor to this sim time [s]")
    parser.add_argument("--duration", type=float, help="the recording's length [s] (with --at)")
    parser.add_argument("--wait", type=float, default=600.0,
                        help="the longest to wait for the page to load and settle [s]")
    parser.add_argument("--min-load", type=float, default=LOAD_S,
                        help=f"never settled sooner than this after the viewer began streaming [s] (default {LOAD_S:g})")
    parser.add_argument("--size", default="1920x1080")
    parser.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))
    fraction = None
    if args.at is not None:
        if not args.duration:
            parser.error("--at needs --duration (the recording's length in sim time)")
        fraction = min(max(args.at / args.duration, 0.0), 1.0)
    with browser(args.chromium, width, height, args.rrd) as (web, grpc, debug):
        source = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        url = f"http://127.0.0.1:{web}/?url={source}&renderer=webgl"
        asyncio.run(capture(debug, url, Path(args.png), args.wait, width, height, fraction, args.min_load))
    print(f"screenshot of {args.rrd}: {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
