"""The ground link: the rover's own loop and the log through link outages (issue 22).

Two network namespaces joined by a veth pair, on the secured configs of `rover keys init`:
the rover (router, sensors, controller, plant in real time) and the ground station (the
logger and a reader, on the ground identity). The rover's end of the veth is taken down for
0.5, 2 and 20 s (``ip link set ... down``: the ground's packets then vanish, as over a radio
out of range), and a read-only session on the viewer's identity is frozen with SIGSTOP.

    sudo python bench/link.py          # about 3 min; writes bench/results/link.json

Figures (bench/results/link.json):

- ``rover_loop_stop_s``: the README's layout (controller on the rover): the longest time the
  rover's loop gave no command that drives (none arrived, or only ``stop``) beyond
  ``STALL_S``, measured on the rover's loopback, worst over the outages (goal 0);
- ``ground_layout_stop_s``: the controller on the ground: seconds from the link going down
  to the plant's watchdog stopping the wheels (its ``cmd_stale`` fault), worst (goal <= 0.25);
- ``resume_s``: seconds from the link coming back to every watched key (imu, F/T, truth,
  wheel state, commands) arriving at the ground again, worst over both layouts (goal <= 2);
- ``hangs``: outages after which some watched key did not arrive again within ``HANG_S``;
- ``log_lost_uncounted``: messages the publishers sent (seen on the rover's loopback) within
  each key's first and last sequence number in the ground's log that are neither in the log
  nor counted as lost in it (its ``rover.holes`` record; goal 0);
- ``slow_reader_stop_s``: the longest stop of the rover's loop (as above) in
  ``SLOW_READER_S`` after the frozen reader stopped reading (goal 0).

Needs root and iproute2 (``ip netns``); without them it says so and exits 0 writing nothing.
The machine is shared: the figures are noisy.

    python bench/link.py --frozen-reader   # about 30 s, loopback, no root; prints only

beside a reader frozen with SIGSTOP (5 kB messages at 1,400 a second, so that its socket
buffers fill within a second), the longest gap a live reader of the same router sees, with
the router forwarding as the publisher asked (BLOCK) and as the stack's routers do (DROP,
services.bus.router_qos and TX_QUEUE), and what the live reader lost.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgspec

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RESULTS = ROOT / "bench" / "results" / "link.json"
OUTAGES_S = (0.5, 2.0, 20.0)
ROVER_NS, GROUND_NS = "lk22-rover", "lk22-ground"
VETH_ROVER, VETH_GROUND = "lk22r", "lk22g"
ROVER_IP, GROUND_IP = "10.222.22.1", "10.222.22.2"
PORT = 17447
STALL_S = 0.1  # a command gap up to this long (five 50 Hz periods) is not a stop [s]
HANG_S = 15.0  # a key not back this long after the link returned: a hang [s]
SETTLE_S = 3.0  # between outages [s]
SLOW_READER_S = 40.0  # watched after the reader froze (the issue saw the stall begin about 12 s after) [s]
# The plant obeys commands answering IMU samples up to this old (0.1 s shipped): on this shared
# machine the ground controller's round trip is often longer, and a plant that refuses every
# command leaves no driving state whose stop the ground layout could time [s]
MAX_CMD_AGE_S = 0.5
WATCHED = ("imu", "ft/fl", "truth", "state/wheels", "cmd/wheels")
ROVER = (sys.executable, "-m", "services.cli")  # `rover` of this interpreter


# -- the probe: a session that records what arrives (run inside a namespace) -----------------
def probe(out: str, zenoh_config: str, connect: str | None, service: str, slow: bool) -> None:
    """Record ``(monotonic s, key, seq, mode or fault code, active)`` of every sample on
    ``rover/ex1/**`` until SIGTERM, then write them as JSON to ``out``; ``out.stale`` holds
    1 while the plant's watchdog has the wheels stopped (its ``cmd_stale`` fault), else 0."""
    from services.bus import Bus, BusConfig, stop_on_signals, wait_for_stop
    stop = stop_on_signals()
    seen: list = []
    decode = msgspec.msgpack.decode

    def on_sample(payload: bytes, key: str) -> None:
        if slow:
            return
        try:
            m = decode(payload)
        except msgspec.DecodeError:
            return
        if isinstance(m, dict):
            seen.append((time.monotonic(), key[len("rover/ex1/"):], m.get("seq"),
                         m.get("mode") or m.get("code"), m.get("active")))
            if key.endswith("/fault/plant") and m.get("code") == "cmd_stale":
                Path(out + ".stale").write_text("1" if m.get("active") else "0")

    config = BusConfig(zenoh_config=zenoh_config, connect=[connect] if connect else None)
    with Bus(config, service) as bus:
        bus.subscribe_raw(bus.keys.all, on_sample)
        print("probe: subscribed", flush=True)
        wait_for_stop(stop)
    Path(out).write_text(json.dumps(seen))


def frozen_reader(endpoint: str, seconds: float = 8.0) -> None:
    """A reader that subscribes to everything and is then frozen (run by --frozen-reader)."""
    from services.bus import Bus, BusConfig
    with Bus(BusConfig(connect=[endpoint]), "frozen") as bus:
        bus.subscribe_raw(bus.keys.all, lambda payload, key: None)
        print("ready", flush=True)
        time.sleep(seconds + 30)


def frozen_reader_gaps(forward_with_drop: bool, seconds: float = 8.0) -> dict:
    """The longest gap [s] at a live reader, and what it lost, beside a frozen one."""
    import socket
    from services.bus import TX_QUEUE, Bus, BusConfig, router_qos
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    code = ("import sys, json, time, zenoh\n"
            "from services.bus import BusConfig\n"
            "cfg = BusConfig(mode='router', listen=[sys.argv[1]]).zenoh()\n"
            "for k, v in json.loads(sys.argv[2]).items(): cfg.insert_json5(k, json.dumps(v))\n"
            "s = zenoh.open(cfg); print('up', flush=True); sys.stdin.readline(); s.close()\n")
    settings = ({"qos/network": router_qos(), **{f"transport/link/tx/queue/{k}": v for k, v in TX_QUEUE.items()}}
                if forward_with_drop else {"qos/network": []})
    router = subprocess.Popen([sys.executable, "-c", code, endpoint, json.dumps(settings)], cwd=ROOT,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    frozen = subprocess.Popen([sys.executable, __file__, "--frozen", endpoint], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    arrivals: list[float] = []
    sent = 0
    try:
        router.stdout.readline()
        frozen.stdout.readline()
        with Bus(BusConfig(connect=[endpoint]), "live") as live, Bus(BusConfig(connect=[endpoint]), "sensors") as pub_bus:
            live.subscribe_raw(live.keys.imu, lambda payload, key: arrivals.append(time.monotonic()))
            pub = pub_bus.publisher(pub_bus.keys.imu, reliable_block=True)  # the lockstep keys' BLOCK
            time.sleep(0.5)
            frozen.send_signal(signal.SIGSTOP)
            payload = b"x" * 5000
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds:
                for _ in range(14):
                    pub.put_raw(payload)
                    sent += 1
                time.sleep(0.01)
            time.sleep(1.0)
    finally:
        frozen.kill()
        frozen.wait()
        router.communicate("\n", timeout=10)
    gaps = [b - a for a, b in zip(arrivals, arrivals[1:])]
    return {"longest_gap_s": round(max(gaps, default=seconds), 3), "sent": sent, "lost": sent - len(arrivals)}


# -- namespaces -------------------------------------------------------------------------------
def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True)


def netns_up() -> None:
    netns_down()
    for ns in (ROVER_NS, GROUND_NS):
        sh("ip", "netns", "add", ns)
        sh("ip", "-n", ns, "link", "set", "lo", "up")
    sh("ip", "link", "add", VETH_ROVER, "netns", ROVER_NS, "type", "veth", "peer", "name",
       VETH_GROUND, "netns", GROUND_NS)
    for ns, dev, ip in ((ROVER_NS, VETH_ROVER, ROVER_IP), (GROUND_NS, VETH_GROUND, GROUND_IP)):
        sh("ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", dev)
        sh("ip", "-n", ns, "link", "set", dev, "up")


def netns_down() -> None:
    for ns in (ROVER_NS, GROUND_NS):
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def link(up: bool) -> float:
    """Take the rover's end of the link up or down; the monotonic time it happened."""
    sh("ip", "-n", ROVER_NS, "link", "set", VETH_ROVER, "up" if up else "down")
    return time.monotonic()


def missing_tools() -> str | None:
    if os.geteuid() != 0:
        return "needs root (network namespaces and a veth pair)"
    if shutil.which("ip") is None:
        return "needs iproute2 (`ip`)"
    probe_ns = "lk22-check"
    r = subprocess.run(["ip", "netns", "add", probe_ns], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe_ns], capture_output=True)
    return None


# -- processes --------------------------------------------------------------------------------
class Procs:
    def __init__(self, work: Path):
        self.work = work
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, ns: str, *argv: str) -> subprocess.Popen:
        log = open(self.work / f"{name}.log", "w")
        p = subprocess.Popen(["ip", "netns", "exec", ns, *argv], stdout=log,
                             stderr=subprocess.STDOUT, cwd=ROOT)
        self.procs[name] = p
        return p

    def rover(self, name: str, ns: str, *argv: str) -> subprocess.Popen:
        return self.start(name, ns, *ROVER, *argv)

    def probe(self, name: str, ns: str, config: Path, service: str, connect: str | None = None,
              slow: bool = False) -> Path:
        out = self.work / f"{name}.json"
        argv = [sys.executable, __file__, "--probe", str(out), "--zenoh-config", str(config),
                "--service", service]
        if connect:
            argv += ["--connect", connect]
        if slow:
            argv += ["--slow"]
        self.start(name, ns, *argv)
        return out

    def stop(self, name: str, timeout_s: float = 25.0) -> int | None:
        p = self.procs.pop(name, None)
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        return p.returncode

    def stop_all(self) -> None:
        for name in list(self.procs)[::-1]:
            self.stop(name, 10.0)


def wait_for(path_log: Path, text: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path_log.exists() and text in path_log.read_text(errors="replace"):
            return
        time.sleep(0.1)
    raise RuntimeError(f"{path_log.name}: no {text!r} within {timeout_s:g} s:\n"
                       f"{path_log.read_text(errors='replace')[-2000:]}")


def wait_driving(stale: Path, timeout_s: float = 20.0, for_s: float = 0.3) -> None:
    """Wait (at most ``timeout_s``) until the plant has obeyed commands for ``for_s``: an
    outage while its watchdog has the wheels stopped anyway would time nothing."""
    deadline = time.monotonic() + timeout_s
    since = None
    while time.monotonic() < deadline:
        driving = not stale.exists() or stale.read_text() == "0"
        since = (since or time.monotonic()) if driving else None
        if since is not None and time.monotonic() - since >= for_s:
            return
        time.sleep(0.01)


def loop_stop_s(samples: list, t0: float, t1: float) -> float:
    """The longest time in [t0, t1] without a driving command (mode not ``stop``), if longer
    than STALL_S, else 0 [s]."""
    times = [t for t, key, _, mode, _ in samples if key == "cmd/wheels" and mode != "stop" and t0 <= t <= t1]
    edges = [t0, *times, t1]
    worst = max(b - a for a, b in zip(edges, edges[1:]))
    return round(worst, 3) if worst > STALL_S else 0.0


def resume_s(samples: list, t_up: float) -> float | None:
    """Seconds from ``t_up`` until every watched key arrived again; None: one never did
    within HANG_S."""
    first = {}
    for t, key, *_ in samples:
        if t >= t_up and key in WATCHED and key not in first:
            first[key] = t
    if set(first) != set(WATCHED) or max(first.values()) - t_up > HANG_S:
        return None
    return round(max(first.values()) - t_up, 3)


def stale_after(samples: list, t_down: float) -> float | str:
    """Seconds from ``t_down`` until the plant's watchdog stopped the wheels (its
    ``cmd_stale`` fault went active); "already stopped" if it was active at ``t_down`` (the
    commands were refused or late before the outage: nothing to measure), "never"."""
    active = False
    for t, key, _, code, on in samples:
        if key != "fault/plant" or code != "cmd_stale":
            continue
        if t >= t_down:
            if active:
                return "already stopped"
            if on:
                return round(t - t_down, 3)
        active = bool(on)
    return "already stopped" if active else "never"


def lost_uncounted(log_path: Path, rover_samples: list) -> tuple[int, int, dict]:
    """(lost, lost and not counted, counted per key) of the ground's log against what the
    rover's loopback saw, per key, within the log's first and last seq of that key."""
    from mcap.reader import make_reader
    from services.logger.mcaplog import read_log
    logged: dict[str, set] = {}
    for m in read_log(log_path):
        if m.message is not None and not m.key.split("/")[2] in ("fault", "alive"):
            logged.setdefault(m.key[len("rover/ex1/"):], set()).add(m.message.seq)
    with open(log_path, "rb") as f:
        meta = {r.name: dict(r.metadata) for r in make_reader(f).iter_metadata()}
    counted = {k.removeprefix("rover/ex1/"): int(v) for k, v in meta.get("rover.holes", {}).items()
               if k.startswith("rover/")}
    sent: dict[str, set] = {}
    for _, key, seq, _, _ in rover_samples:
        if key in logged and seq is not None:
            sent.setdefault(key, set()).add(seq)
    lost = uncounted = 0
    for key, seqs in logged.items():
        lo, hi = min(seqs), max(seqs)
        missing = sum(1 for s in sent.get(key, ()) if lo <= s <= hi and s not in seqs)
        lost += missing
        uncounted += max(0, missing - counted.get(key, 0))
    return lost, uncounted, counted


# -- the run ------------------------------------------------------------------------------------
def keys_init(directory: Path) -> Path:
    argv = [*ROVER, "keys", "init", str(directory), "--router-endpoint", f"tls/{ROVER_IP}:{PORT}"]
    help_text = subprocess.run([*ROVER, "keys", "init", "--help"], capture_output=True, text=True).stdout
    if "--for" in help_text:
        argv += ["--for", "sim"]
    subprocess.run(argv, check=True, capture_output=True)
    return directory


def run(outages: tuple[float, ...], work: Path) -> dict:
    keys = keys_init(work / "keys")
    remote = f"tls/{ROVER_IP}:{PORT}"
    procs = Procs(work)
    figures: dict = {"outages_s": list(outages)}
    try:
        netns_up()
        procs.rover("router", ROVER_NS, "router", "--zenoh-config", str(keys / "router.json5"))
        wait_for(work / "router.log", "router listening")
        procs.rover("sensors", ROVER_NS, "sensors", "--backend", "sim", "--zenoh-config", str(keys / "sensors.json5"))
        procs.rover("controller", ROVER_NS, "controller", "--zenoh-config", str(keys / "controller.json5"))
        rover_out = procs.probe("rover-probe", ROVER_NS, keys / "logger.json5", "probe")
        ground_out = procs.probe("ground-probe", GROUND_NS, keys / "ground.json5", "probe")
        log_path = work / "ground.mcap"
        procs.rover("logger", GROUND_NS, "logger", "--out", str(log_path), "--zenoh-config", str(keys / "ground.json5"))
        for name in ("rover-probe", "ground-probe"):
            wait_for(work / f"{name}.log", "probe: subscribed")
        wait_for(work / "logger.log", "logger: recording")
        procs.rover("plant", ROVER_NS, "plant", "--distance", "1000", "--duration", "3000", "--max-cmd-age", str(MAX_CMD_AGE_S), "--zenoh-config", str(keys / "plant.json5"))
        wait_for(work / "plant.log", "plant realtime", 120.0)
        t_quiet = time.monotonic()
        time.sleep(SETTLE_S + 5)
        t_quiet = (t_quiet + 2, time.monotonic())  # the loop's own stalls on this machine, no outage

        events = []  # (layout, outage, t_down, t_up)
        for d in outages:
            t_down = link(False)
            time.sleep(d)
            t_up = link(True)
            events.append(("rover", d, t_down, t_up))
            time.sleep(min(HANG_S, max(SETTLE_S, 2 * d)) + 1)
        t_freeze = time.monotonic() + 2
        procs.probe("slow-reader", GROUND_NS, keys / "viz.json5", "probe", connect=remote, slow=True)
        wait_for(work / "slow-reader.log", "probe: subscribed")
        time.sleep(max(0.0, t_freeze - time.monotonic()))
        procs.procs["slow-reader"].send_signal(signal.SIGSTOP)
        t_freeze = time.monotonic()
        time.sleep(SLOW_READER_S)
        t_thaw = time.monotonic()
        procs.stop("slow-reader")

        # the controller on the ground
        procs.stop("controller")
        procs.rover("ground-controller", GROUND_NS, "controller", "--zenoh-config",
                    str(keys / "controller.json5"), "--connect", remote)
        time.sleep(SETTLE_S + 2)
        for d in outages:
            wait_driving(Path(str(rover_out) + ".stale"))
            t_down = link(False)
            time.sleep(d)
            t_up = link(True)
            events.append(("ground", d, t_down, t_up))
            time.sleep(min(HANG_S, max(SETTLE_S, 2 * d)) + 1)
        logger_code = procs.stop("logger")
        procs.stop("ground-controller")
        procs.stop("plant")
        procs.stop("rover-probe")
        procs.stop("ground-probe")
        rover = json.loads(rover_out.read_text())
        ground = json.loads(ground_out.read_text())

        stops, ground_stops, resumes, hangs = [], [], [], 0
        detail = []
        for layout, d, t_down, t_up in events:
            r = resume_s(ground, t_up)
            hangs += r is None
            resumes.append(HANG_S if r is None else r)
            row = {"layout": layout, "outage_s": d, "resume_s": r}
            if layout == "rover":
                row["loop_stop_s"] = loop_stop_s(rover, t_down, t_up + (r or HANG_S) + 1)
                stops.append(row["loop_stop_s"])
            else:
                s = stale_after(rover, t_down)
                row["wheels_stop_s"] = s
                if s != "already stopped":
                    ground_stops.append(HANG_S if s == "never" else s)
            detail.append(row)
        lost, uncounted, counted = lost_uncounted(log_path, rover)
        figures.update({
            "rover_loop_stop_s": max(stops),
            "ground_layout_stop_s": max(ground_stops, default=None),
            "resume_s": max(resumes),
            "log_lost_uncounted": uncounted,
            "slow_reader_stop_s": loop_stop_s(rover, t_freeze, t_thaw),
            "hangs": hangs,
        })
        print(json.dumps({"outages": detail, "quiet_loop_stop_s": loop_stop_s(rover, *t_quiet), "log_lost": lost, "log_holes_counted": counted,
                          "logger_exit": logger_code}, indent=1), flush=True)
        return figures
    finally:
        procs.stop_all()
        netns_down()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--outages", type=float, nargs="+", default=list(OUTAGES_S), metavar="S")
    parser.add_argument("--keep", action="store_true", help="keep the work directory (logs, log file)")
    parser.add_argument("--frozen-reader", action="store_true",
                        help="only the frozen-reader check on loopback (prints, writes nothing)")
    parser.add_argument("--frozen", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--probe", help=argparse.SUPPRESS)
    parser.add_argument("--zenoh-config", help=argparse.SUPPRESS)
    parser.add_argument("--connect", help=argparse.SUPPRESS)
    parser.add_argument("--service", default="probe", help=argparse.SUPPRESS)
    parser.add_argument("--slow", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.probe:
        probe(args.probe, args.zenoh_config, args.connect, args.service, args.slow)
        return 0
    if args.frozen:
        frozen_reader(args.frozen)
        return 0
    if args.frozen_reader:
        for name, drop in (("BLOCK (as published)", False), ("DROP (the stack's routers)", True)):
            print(f"router forwarding {name}: {json.dumps(frozen_reader_gaps(drop))}", flush=True)
        return 0
    why = missing_tools()
    if why:
        print(f"bench/link.py: skipped: {why}; nothing written", flush=True)
        return 0
    work = Path(tempfile.mkdtemp(prefix="link-bench-"))
    try:
        figures = run(tuple(args.outages), work)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"work directory kept: {work}")
    print(json.dumps(figures, indent=1))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(figures, indent=1) + "\n")
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
