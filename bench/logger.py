"""Highest offered rate `rover logger` records with zero loss, beside a bare zenoh subscriber.

The bench process publishes real encoded messages of the stack (Imu, Wrench per wheel, Truth,
WheelCommand, ControllerStatus, in the proportions of a run of EX1, configs/rovers/ex1.toml:
per IMU sample one F/T sample per wheel and a truth sample, a command and a status every fourth;
CYCLES cycles of stamps 5 ms apart, then again from the start) on their real keys, through a
`rover router`, at an offered rate stepped up until a trial loses messages or cannot be
offered. Each step is run twice, once into a fresh `rover logger` (counted in its MCAP file)
and once into a bare zenoh subscriber that only counts (this file run with --bare; it imports
zenoh on purpose: it is the floor, not part of the stack). The logger runs with a queue of
10,000 samples so that a writer slower than the offered rate overflows it within the trial
(and counts the loss) rather than catching up afterwards. A logger trial is lossless when every
message put is in the file on its data key and the channels the logger derives from the truth
are complete: one foxglove/tf per truth, one foxglove/path per second of the truth's clock
(the writer's rule, replayed on the truths put). Puts are batched every
millisecond, non-express and blocking (a subscriber that cannot keep up slows the publisher,
so the achieved rate is checked too).

    python bench/logger.py [--duration 4] [--rates 20000,30000,...]

Writes bench/results/logger.json: rate_msgs_per_s, lost, bare_rate_msgs_per_s, ratio, steps (each
with the derived channels' counts, expected and recorded, and the logger's CPU seconds), and
cpu_us_per_msg: the logger's CPU per message, a figure the machine's load moves little (its
rusage with --cpu-messages put as fast as the bus takes them, less its rusage for none),
file_bytes_per_msg: that trial's MCAP file over the messages in it, and polled_floor: what
zenoh-python alone costs a polled subscriber per sample at 100,000 msg/s (taking each sample,
and also copying its payload and key, as the logger's take does: CPU us a sample received).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from schemas.keys import Keys  # noqa: E402
from services.bus import Bus, BusConfig  # noqa: E402

DEFAULT_RATES = [20_000, 30_000, 40_000, 50_000, 60_000, 70_000, 80_000, 100_000, 120_000, 150_000,
                 200_000, 300_000, 400_000]
QUEUE = 10_000  # the logger's queue in the bench: a writer slower than the rate overflows it in
# a few seconds instead of catching up after the trial (the default queue is 200,000)
ACHIEVED_MIN = 0.97  # a trial counts only if at least this share of the offered rate was put
SETTLED_CPU_S = 0.2  # a logger using less CPU than this in a second has written what it got
# (idle it polls its queue: a few % of a core on a loaded machine)
CYCLES = 500  # distinct cycles of the traffic (10 s of a run at 200 Hz), then they repeat


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_client(endpoint: str) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return cfg


def traffic(keys: Keys, rover=None, cycles: int = CYCLES) -> list[tuple[str, bytes]]:
    """``cycles`` cycles of ``(key, payload)`` in the proportions of a run of ``rover``
    (default EX1: 26 messages, 4 x (IMU, 4 F/T, truth) + a command and a status), stamps
    5 ms apart; no truth is the run's last (``done``)."""
    import msgspec

    from services.rover import load_rover
    from tests.test_logger_support import sample_stream

    rover = rover or load_rover()
    by_key: dict[str, list[bytes]] = {}
    for key, msg in sample_stream(4 * cycles + 1, dt_ns=5_000_000, rover=rover):
        by_key.setdefault(key, []).append(msgspec.msgpack.encode(msg))
    cycle = []
    for c in range(cycles):
        for i in range(4 * c, 4 * c + 4):
            cycle.append((keys.imu, by_key[keys.imu][i]))
            cycle += [(keys.ft(w), by_key[keys.ft(w)][i]) for w in rover.names]
            cycle.append((keys.truth, by_key[keys.truth][i]))
        cycle += [(keys.cmd_wheels, by_key[keys.cmd_wheels][4 * c]),
                  (keys.controller_status, by_key[keys.controller_status][4 * c])]
    return cycle


def derived_expected(cycle: list[tuple[str, bytes]], sent: int, keys: Keys) -> dict[str, int]:
    """The derived messages the logger owes for the first ``sent`` messages of the cycled
    traffic: a transform per truth, a path whenever the truth's clock reaches the next
    publish time (mcaplog's rule: PATH_PUBLISH_NS after the last one, or a done truth)."""
    import msgspec

    from schemas.messages import Truth
    from services.logger.views import PATH_PUBLISH_NS

    decode = msgspec.msgpack.Decoder(Truth).decode
    truths = [decode(p) for k, p in cycle if k == keys.truth]
    per_cycle = len(truths)
    full, rest = divmod(sent, len(cycle))
    n_truths = full * per_cycle + sum(1 for k, _ in cycle[:rest] if k == keys.truth)
    paths, next_ns = 0, None
    for i in range(n_truths):
        truth = truths[i % per_cycle]
        if next_ns is None or truth.stamp_ns >= next_ns or truth.done:
            paths, next_ns = paths + 1, truth.stamp_ns + PATH_PUBLISH_NS
    return {"tf": n_truths, "path": paths}


def offer(session: zenoh.Session, cycle: list[tuple[str, bytes]], rate: float, duration_s: float) -> tuple[int, float]:
    """Put ``rate`` msg/s for ``duration_s`` in 1 ms batches; returns (messages put, seconds)."""
    pubs = {key: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                           express=False) for key in {k for k, _ in cycle}}
    plan = [(pubs[k].put, zenoh.ZBytes(p)) for k, p in cycle]
    n, total, i = 0, int(rate * duration_s), 0
    t0 = time.perf_counter()
    while n < total:
        due = min(total, int(rate * (time.perf_counter() - t0)) + 1)
        while n < due:
            put, payload = plan[i]
            put(payload)
            i = i + 1 if i + 1 < len(plan) else 0
            n += 1
        sleep = (n / rate) - (time.perf_counter() - t0)
        if sleep > 0:
            time.sleep(min(sleep, 0.001))
    elapsed = time.perf_counter() - t0
    for pub in pubs.values():
        pub.undeclare()
    return n, elapsed


def recorded(path: Path, keys: Keys) -> dict[str, int]:
    """Messages in the log: ``data`` on the bus's data keys (not the logger's faults, not
    the derived channels), and the derived ``tf`` and ``path``."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    got = {"data": 0, "tf": 0, "path": 0}
    derived = {f"{keys.root}/foxglove/tf": "tf", f"{keys.root}/foxglove/path": "path"}
    for cid, n in summary.statistics.channel_message_counts.items():
        topic = summary.channels[cid].topic
        if topic in derived:
            got[derived[topic]] += n
        elif not topic.startswith(keys.root + "/fault/"):
            got["data"] += n
    return got


def cpu_seconds(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has used so far (/proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def trial(kind: str, endpoint: str, cycle, rate: float, duration_s: float, workdir: Path) -> dict:
    keys = Keys()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    out = workdir / f"logger-{int(rate)}.mcap"
    if kind == "logger":
        cmd = [sys.executable, "-m", "services.cli", "logger", "--out", str(out), "--connect", endpoint,
               "--queue", str(QUEUE)]
        token = "logger"
    else:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--bare", "--connect", endpoint]
        token = "bare"
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    cpu_s = 0.0
    try:
        with Bus(BusConfig(connect=[endpoint]), "bench") as bus:
            if not bus.wait_alive({token}, 20):
                raise RuntimeError(f"{kind} did not come up")
            time.sleep(0.3)
            with zenoh.open(zenoh_client(endpoint)) as session:
                sent, elapsed = offer(session, cycle, rate, duration_s)
            time.sleep(0.5)
        cpu_s = cpu_seconds(proc.pid)
    finally:
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    step = {"kind": kind, "offered": rate}
    if kind == "logger":
        counts = recorded(out, keys)
        out.unlink()
        got = counts.pop("data")
        expected = derived_expected(cycle, sent, keys)
        derived_ok = counts == expected
        step.update(derived_expected=expected, derived_recorded=counts)
    else:
        got, derived_ok = int(stdout.strip().splitlines()[-1]), True
    achieved = sent / elapsed
    step["cpu_s"] = round(cpu_s, 2)
    return {**step, "achieved": round(achieved), "sent": sent, "received": got, "lost": sent - got,
            "ok": sent == got and derived_ok and achieved >= ACHIEVED_MIN * rate}


def cpu_per_message(endpoint: str, cycle, messages: int, workdir: Path) -> dict:
    """CPU microseconds the logger spends per message, whatever the machine's load: the
    logger's CPU seconds (its rusage at exit) with ``messages`` put as fast as the bus takes
    them (blocking puts, a queue that holds them all), less its CPU for none (start-up,
    provenance, shutdown), over the messages it recorded."""
    keys = Keys()
    cpu = {}
    for n in (0, messages):
        out = workdir / f"cpu-{n}.mcap"
        with open(workdir / "cpu.log", "w") as log:
            proc = subprocess.Popen([sys.executable, "-m", "services.cli", "logger", "--out", str(out),
                                     "--connect", endpoint, "--queue", str(messages + 1000)],
                                    cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
            with Bus(BusConfig(connect=[endpoint]), "bench") as bus:
                if not bus.wait_alive({"logger"}, 20):
                    raise RuntimeError("logger did not come up")
                time.sleep(0.3)
                if n:
                    with zenoh.open(zenoh_client(endpoint)) as session:
                        offer(session, cycle, 10 * n, n / (10 * n))  # as fast as it goes
                before = -1.0
                while cpu_seconds(proc.pid) - before > SETTLED_CPU_S:  # until it has taken them
                    before = cpu_seconds(proc.pid)
                    time.sleep(1.0)
            proc.send_signal(signal.SIGINT)
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
        got = recorded(out, keys)["data"]
        size = out.stat().st_size
        out.unlink()
        cpu[n] = usage.ru_utime + usage.ru_stime
    # per message recorded: on a loaded machine some arrive after the stop (late, counted by
    # the logger) and cost it next to nothing
    return {"cpu_us_per_msg": round(1e6 * (cpu[messages] - cpu[0]) / got, 2),
            "cpu_s_idle": round(cpu[0], 2), "cpu_s_with_messages": round(cpu[messages], 2),
            "cpu_messages": messages, "cpu_messages_recorded": got,
            "file_bytes_per_msg": round(size / got, 1)}  # the whole file (provenance included) a message


FLOOR_RATE = 100_000  # msg/s offered to the polled floor subscribers
FLOOR_TAKES = ("try_recv", "try_recv+payload+key")  # what the floor subscriber does per sample


def polled_floor(endpoint: str, cycle, duration_s: float) -> dict:
    """zenoh-python's own cost per sample, without the logger: a subscriber on a polled FIFO
    (as Bus.subscribe_polled) that only takes each sample, or also copies its payload and
    key to Python (what the logger's take does), at FLOOR_RATE for ``duration_s``: its CPU
    microseconds (every thread) per sample received, and how many it received."""
    out = {}
    for take in FLOOR_TAKES:
        proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--polled", take,
                                 "--connect", endpoint], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            with Bus(BusConfig(connect=[endpoint]), "bench") as bus:
                if not bus.wait_alive({"bare"}, 20):
                    raise RuntimeError("polled subscriber did not come up")
                time.sleep(0.3)
                cpu0 = cpu_seconds(proc.pid)
                with zenoh.open(zenoh_client(endpoint)) as session:
                    sent, _ = offer(session, cycle, FLOOR_RATE, duration_s)
                time.sleep(0.5)
                cpu_s = cpu_seconds(proc.pid) - cpu0
        finally:
            proc.send_signal(signal.SIGINT)
            stdout, _ = proc.communicate(timeout=60)
        got = int(stdout.strip().splitlines()[-1])
        out[take] = {"cpu_us_per_msg": round(1e6 * cpu_s / max(got, 1), 2), "sent": sent, "received": got}
    return out


def polled_main(endpoint: str, take: str) -> None:
    """A floor: a polled subscriber on rover/** taking up to 1,024 samples at a time (and,
    with take ``try_recv+payload+key``, copying each payload and key as the logger does);
    prints the count at exit."""
    count = 0
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    copy = take != FLOOR_TAKES[0]
    with zenoh.open(zenoh_client(endpoint)) as session:
        sub = session.declare_subscriber(Keys().all, zenoh.handlers.FifoChannel(4096))
        token = session.liveliness().declare_token(Keys().alive("bare"))
        try_recv = sub.try_recv
        while not stop.is_set():
            got = 0
            for _ in range(1024):
                sample = try_recv()
                if sample is None:
                    break
                if copy:
                    sample.payload.to_bytes(), str(sample.key_expr)
                got += 1
            count += got
            if not got:
                time.sleep(0.002)
        token.undeclare()
        sub.undeclare()
    print(count, flush=True)


def bare_main(endpoint: str) -> None:
    """The floor: a zenoh subscriber on rover/** that only counts; prints the count at exit."""
    count = 0

    def on_sample(_sample) -> None:
        nonlocal count
        count += 1

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    with zenoh.open(zenoh_client(endpoint)) as session:
        sub = session.declare_subscriber(Keys().all, on_sample)
        token = session.liveliness().declare_token(Keys().alive("bare"))
        stop.wait()
        token.undeclare()
        sub.undeclare()
    print(count, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=4.0, help="seconds per trial (default 4)")
    parser.add_argument("--rates", help="comma-separated offered rates [msg/s]")
    parser.add_argument("--cpu-messages", type=int, default=100_000,
                        help="messages of the CPU-per-message trial (default 100,000; 0: none)")
    parser.add_argument("--bare", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--polled", choices=FLOOR_TAKES, help=argparse.SUPPRESS)
    parser.add_argument("--connect", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.bare:
        return bare_main(args.connect)
    if args.polled:
        return polled_main(args.connect, args.polled)
    rates = [float(r) for r in args.rates.split(",")] if args.rates else DEFAULT_RATES
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", endpoint],
                              cwd=ROOT, stdout=subprocess.DEVNULL)
    cycle = traffic(Keys())
    sizes = sorted({len(p) for _, p in cycle})
    print(f"message sizes {sizes} B, {len(cycle)} per cycle; {args.duration:g} s per trial")
    steps, best = [], {"logger": None, "bare": None}
    cpu: dict = {}
    floor: dict = {}
    try:
        time.sleep(1.0)
        with tempfile.TemporaryDirectory() as tmp:
            if args.cpu_messages:
                cpu = cpu_per_message(endpoint, cycle, args.cpu_messages, Path(tmp))
                print(f"logger CPU: {cpu['cpu_us_per_msg']} us a message ({cpu['cpu_messages_recorded']} "
                      f"of {cpu['cpu_messages']} recorded; {cpu['cpu_s_idle']} s without any)", flush=True)
            for kind in ("logger", "bare"):
                for rate in rates:
                    step = trial(kind, endpoint, cycle, rate, args.duration, Path(tmp))
                    steps.append(step)
                    print(f"{kind:>6}: offered {rate:>8.0f}/s achieved {step['achieved']:>8}/s "
                          f"lost {step['lost']:>6} {'ok' if step['ok'] else 'FAIL'}", flush=True)
                    if not step["ok"]:
                        break
                    best[kind] = step
            floor = polled_floor(endpoint, cycle, args.duration)
            print("zenoh-python floor at %d msg/s: " % FLOOR_RATE + ", ".join(
                f"{take} {f['cpu_us_per_msg']} us a message ({f['received']} of {f['sent']})"
                for take, f in floor.items()), flush=True)
    finally:
        router.send_signal(signal.SIGINT)
        router.wait(20)
    logger_rate = best["logger"]["offered"] if best["logger"] else 0.0
    bare_rate = best["bare"]["offered"] if best["bare"] else 0.0
    failed_logger = next((s for s in steps if s["kind"] == "logger" and not s["ok"]), None)
    result = {
        "rate_msgs_per_s": logger_rate,
        "lost": best["logger"]["lost"] if best["logger"] else None,
        "bare_rate_msgs_per_s": bare_rate,
        "ratio": logger_rate / bare_rate if bare_rate else None,
        "bare_capped_by_rates": bool(best["bare"]) and best["bare"]["offered"] == rates[-1],
        "logger_first_failure": failed_logger,
        **cpu,
        "polled_floor": floor,
        "loadavg": [round(x, 2) for x in os.getloadavg()],
        "duration_s": args.duration,
        "message_sizes_bytes": sizes,
        "cores": os.cpu_count(),
        "steps": steps,
    }
    out = ROOT / "bench" / "results" / "logger.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"logger: {logger_rate:.0f} msg/s with zero loss; bare subscriber: {bare_rate:.0f} msg/s"
          f"{' (the highest rate tried)' if result['bare_capped_by_rates'] else ''}; "
          f"ratio {result['ratio'] or 0:.2f} -> {out}")


if __name__ == "__main__":
    main()
