"""The live web viewer on a realtime `rover up`: time to the first live frame, and how far behind it falls.

    python bench/viewer_live.py [--push] [--distance 4] [--interval 3] [--frames DIR]

What a researcher does: the browser is open (headless Chromium, software WebGL, as
bench/screenshots.py), `rover up --mode realtime --grpc-port G` starts, and the page is opened
on the live stream when `rover up` prints `live: rerun --connect ...` (a page opened before does
not retry: docs/viewer.md). With ``--push`` the page is open before `rover up`, on the viewer's
own proxy (``rerun --serve-web --bind 127.0.0.1 --port P``), and `rover up --viewer
rerun+http://127.0.0.1:P/proxy` pushes the run to it. From then on the page is captured every ``--interval`` seconds
until it stands still after the run (or ``--tail`` seconds past it). The figures, in seconds of
wall time from the start of `rover up`:

- ``watch_s``: `rover up` prints where to watch (every service is up; the plant starts next);
- ``streaming_s``: the viewer's console says it streams from the gRPC endpoint;
- ``first_frame_s``: the first capture that differs from the page as it stood when streaming
  began (the layout with the run's first data; check it in the saved frames);
- ``run_end_s``: `rover up` returns; ``last_change_s``: the last capture that still differed
  from the one before (the viewer still catching up after the run, when later than run_end_s).

The frames (``--frames``, default a temporary directory) are named by their time from the
start of `rover up`: the sim time the viewer shows on them (the time panel's label, bottom right)
against that wall time is how far behind the live view is. Run it in a network namespace of its
own (`rover up` and the viewer use free loopback ports). Writes bench/results/viewer_live.json.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bench.screenshots import browser, free_port, open_page, stop_group  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "viewer_live{}.json"  # "-push" with --push
WATCH = "live: rerun --connect"  # rover up, once every service is up (the plant starts next)


class Lines:
    """A process's stdout lines, each with its time from ``t0`` [s], read in a thread."""

    def __init__(self, proc: subprocess.Popen, t0: float):
        self.lines: list[tuple[float, str]] = []
        self._thread = threading.Thread(target=self._read, args=(proc, t0), daemon=True)
        self._thread.start()

    def _read(self, proc, t0) -> None:
        for line in proc.stdout:
            self.lines.append((time.monotonic() - t0, line.rstrip()))

    def first(self, text: str) -> float | None:
        return next((t for t, line in self.lines if text in line), None)


async def watch(debug_port: int, url: str, command: list[str], env: dict, frames: Path, interval_s: float,
                tail_s: float, size: tuple[int, int], push: bool) -> tuple[dict, Lines]:
    """Run ``command`` (`rover up`) with the page opened before it (``push``) or when viz says
    where to watch; capture the page every ``interval_s`` until it stands still after the run."""
    async with open_page(debug_port, *size) as page:
        if push:  # the page is open, on the viewer's proxy, before the run
            await page.call("Page.navigate", url=url)
            await asyncio.sleep(interval_s)
        t0 = time.monotonic()
        rover = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                 text=True, start_new_session=True)
        try:
            out = Lines(rover, t0)
            if not push:  # the page is opened once viz says where to watch (it would not retry)
                while out.first(WATCH) is None:
                    if rover.poll() is not None:
                        raise RuntimeError("rover up ended before viz served its stream:\n"
                                           + "\n".join(line for _, line in out.lines[-20:]))
                    await asyncio.sleep(0.1)
                await page.call("Page.navigate", url=url)
            at_stream, first, last_change, previous, run_end, captures = None, None, None, None, None, 0
            while True:
                await asyncio.sleep(interval_s)
                data = (await page.call("Page.captureScreenshot", format="png"))["data"]
                now = time.monotonic() - t0
                digest = hashlib.sha1(data.encode()).hexdigest()
                (frames / f"{now:07.1f}s.png").write_bytes(base64.b64decode(data))
                captures += 1
                if page.streaming and at_stream is None:
                    at_stream = digest  # the page as it stood when the stream began
                elif at_stream is not None and first is None and digest != at_stream:
                    first = now
                if previous is not None and digest != previous:
                    last_change = now
                previous = digest
                if run_end is None and rover.poll() is not None:
                    run_end = now
                if run_end is not None and (last_change is None or now - last_change >= 2 * interval_s
                                            or now - run_end > tail_s):
                    break
            rover.wait(600)
        finally:
            stop_group(rover)
    streaming = page.streaming[0] - t0 if page.streaming else None  # < 0: before the run (--push)
    return dict(streaming_s=streaming, first_frame_s=first, last_change_s=last_change, run_end_s=run_end,
                captures=captures), out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--push", action="store_true",
                        help="open the page before the run on the viewer's proxy; rover up --viewer pushes to it")
    parser.add_argument("--distance", type=float, default=4.0, help="the run's distance [m] (default 4)")
    parser.add_argument("--interval", type=float, default=3.0, help="between two captures [s] (default 3)")
    parser.add_argument("--tail", type=float, default=180.0,
                        help="capture at most this long after the run while the page still changes [s]")
    parser.add_argument("--frames", type=Path, help="keep the captures here (default: a temporary directory)")
    parser.add_argument("--size", default="1920x1080")
    parser.add_argument("--chromium", default="/usr/bin/chromium")
    args = parser.parse_args(argv)
    size = tuple(int(v) for v in args.size.split("x"))
    env = dict(os.environ, RERUN_TELEMETRY="0", TELEMETRY_ENABLED="false")
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="viewer-live-") as tmp, browser(args.chromium, *size) as (web, proxy, debug):
        frames = args.frames or Path(tmp) / "frames"
        frames.mkdir(parents=True, exist_ok=True)
        grpc = free_port()
        live = ["--viewer", f"rerun+http://127.0.0.1:{proxy}/proxy"] if args.push else ["--grpc-port", str(grpc)]
        command = [sys.executable, "-m", "services.cli", "up", "--mode", "realtime", "--port", str(free_port()),
                   *live, "--distance", f"{args.distance:g}", "--runs-dir", f"{tmp}/runs", "--run-name", "live"]
        source = urllib.parse.quote(f"rerun+http://127.0.0.1:{proxy if args.push else grpc}/proxy", safe="")
        url = f"http://127.0.0.1:{web}/?url={source}&renderer=webgl"
        figures, out = asyncio.run(watch(debug, url, command, env, frames, args.interval, args.tail, size, args.push))
    figures = dict(watch_s=out.first(WATCH), **figures)
    notes = [line for _, line in out.lines if line.startswith("viz:") or "overrun" in line or "imu_stale" in line]
    result = dict(figures, push=args.push, distance_m=args.distance, interval_s=args.interval, load_before=load_before,
                  load_after=os.getloadavg(), cores=os.cpu_count(), frames=str(frames) if args.frames else None,
                  command=" ".join(["rover", *command[4:]]), notes=notes[-8:])
    for key in ("watch_s", "streaming_s", "first_frame_s", "run_end_s", "last_change_s"):
        value = result[key]
        print(f"{key:14s} {'-' if value is None else f'{value:.1f} s'}")
    print(f"load before {load_before[0]:.1f}, after {result['load_after'][0]:.1f} on {os.cpu_count()} cores")
    print("\n".join(notes[-8:]))
    results = Path(str(RESULTS).format("-push" if args.push else ""))
    results.parent.mkdir(parents=True, exist_ok=True)
    results.write_text(json.dumps(result, indent=2) + "\n")
    print(f"-> {results.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
