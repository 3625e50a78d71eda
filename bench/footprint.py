"""CPU and memory of every service of a realtime `rover up`, from /proc.

Runs `rover up` (realtime, the paper's setup: 50 Hz control, the IMU at 200 Hz; the viewer
feed writes only its .rrd: --grpc-port 0) and samples each service process (a child of
`rover up`, named by its `rover <service>` command) every --interval seconds from --warmup s
after the plant started until it ends: CPU % of one core over that window (user + system
ticks of /proc/<pid>/stat) and the resident set size (VmRSS of /proc/<pid>/status, the
largest sample). The window opens once every service `rover up` starts for this run
(services.up.service_commands: the router too) is running under its own name, so each is
measured over the same seconds; a service missing from the window fails the benchmark.

    python bench/footprint.py [--distance 10] [--warmup 3] [--interval 0.5]

Beside them, over the same window, a bare zenoh subscriber of the same IMU stream (bench/echo.py
receiving only, a client of the same router): ``bare_imu_subscriber_cpu_pct``, the floor under
the controller's figure that Python and zenoh set before any of our code runs.

Writes bench/results/footprint.json: <service>_cpu_pct and <service>_rss_mb for every
service (controller_cpu_pct, controller_rss_mb, plant_cpu_pct, ...), the bare subscriber's,
window_s, loadavg.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
TICK = os.sysconf("SC_CLK_TCK")
BARE = "bare_imu_subscriber"  # bench/echo.py receiving the IMU stream only


def expected_services() -> set[str]:
    """The services `rover up --grpc-port 0` starts (the viewer feed writes its .rrd)."""
    from services.plant.scenario import DEFAULT_SCENARIO
    from services.up import service_commands

    return set(service_commands("tcp/127.0.0.1:0", DEFAULT_SCENARIO, "realtime", "decel", None, 0,
                                "run.mcap", rrd="run.rrd"))


def children(pid: int) -> dict[str, int]:
    """``{service: pid}`` of the `rover <service>` processes whose parent is ``pid`` (a child
    between fork and exec still shows `rover up`'s own command line: it is named "up")."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status = (entry / "status").read_text()
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        ppid = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("PPid:"))
        if ppid == pid and b"services.cli" in argv:
            found[argv[argv.index(b"services.cli") + 1].decode()] = int(entry.name)
    return found


def sample(pid: int) -> tuple[float, float] | None:
    """(CPU seconds so far, RSS in MB) of ``pid``; None once it has exited."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    rss_kb = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")), 0)
    return (int(stat[11]) + int(stat[12])) / TICK, rss_kb / 1024


def measure(distance: float, warmup_s: float, interval_s: float) -> dict:
    from services.lab.trials import free_endpoint

    expected = expected_services()
    endpoint = free_endpoint()  # the router's (rover up --port): the bare subscriber connects there
    port = endpoint.rsplit(":", 1)[1]
    with tempfile.TemporaryDirectory() as tmp:
        up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--grpc-port", "0",
                               "--port", port, "--distance", str(distance), "--runs-dir", tmp,
                               "--run-name", "footprint"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        bare = None
        try:
            procs: dict[str, int] = {}
            while not expected <= procs.keys() and up.poll() is None:
                procs = children(up.pid)
                if "logger" in procs and bare is None:  # the router listens: the bare subscriber joins
                    bare = subprocess.Popen([sys.executable, str(ROOT / "bench" / "echo.py"), "--connect",
                                             endpoint, "--ping", "rover/ex1/imu", "--pong", ""])
                time.sleep(0.1)
            procs = {name: pid for name, pid in procs.items() if name in expected}
            if bare is not None:
                procs[BARE] = bare.pid
            time.sleep(warmup_s)
            first = {name: sample(pid) for name, pid in procs.items()}
            t0 = time.monotonic()
            last, t1, rss = dict(first), t0, {name: s[1] for name, s in first.items() if s}
            while True:
                time.sleep(interval_s)
                now = {name: sample(pid) for name, pid in procs.items()}
                if now.get("plant") is None:  # the run ended: keep the window before it
                    break
                last, t1 = now, time.monotonic()
                for name, s in now.items():
                    if s:
                        rss[name] = max(rss.get(name, 0.0), s[1])
            output = up.communicate(timeout=600)[0]  # viz and the logger drain slowly under load
        finally:
            if up.poll() is None:
                up.kill()
                up.wait()
            if bare is not None:
                bare.terminate()
                bare.wait(10)
    if up.returncode != 0:
        raise SystemExit(f"rover up failed ({up.returncode}):\n{output}")
    window = t1 - t0
    missing = sorted(name for name in expected | {BARE} if not (first.get(name) and last.get(name)))
    if missing:
        raise SystemExit(f"not measured: {', '.join(missing)} (not running through the window)")
    if window <= 0:
        raise SystemExit("the run ended before the measurement window: give a longer --distance")
    result: dict = {"window_s": round(window, 2)}
    for name in sorted(procs):
        if first.get(name) and last.get(name):
            result[f"{name}_cpu_pct"] = round(100 * (last[name][0] - first[name][0]) / window, 2)
            result[f"{name}_rss_mb"] = round(rss[name], 1)
    result["loadavg"] = Path("/proc/loadavg").read_text().split()[:3]
    result["cores"] = os.cpu_count()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--distance", type=float, default=10.0, help="run length [m] (default 10: 20 s)")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds after the plant starts (default 3)")
    parser.add_argument("--interval", type=float, default=0.5, help="seconds between samples (default 0.5)")
    args = parser.parse_args()
    result = measure(args.distance, args.warmup, args.interval)
    for key, value in result.items():
        print(f"{key:24s} {value}")
    path = ROOT / "bench" / "results" / "footprint.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"-> {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
