"""The binding's floor: CPU per message of bare zenoh-python, publisher -> router -> subscribers.

    python bench/zenoh_floor.py [--rates 200 1000 5000 20000] [--subscribers 1 2] [--seconds 8]

Three kinds of bare Python processes, none of our code: a router session, N client
subscribers (a callback that takes the payload's bytes) and one client publisher of 150-byte
express puts paced at each rate. Over ``--seconds`` the CPU time of each process (user +
system, /proc/<pid>/stat) divided by the messages offered: microseconds of CPU per message
in the publisher, the router and each subscriber, and their total. A lockstep trial is a
chain of such hops with one message in flight at a time, so its cost per message is the
paced figure at its own rate (about 1,400 messages a simulated second, see `rover log info`
of a trial), not the batched one a flood gets.

It imports zenoh directly on purpose: it is the baseline, not part of the stack.

Writes bench/results/zenoh_floor.json: ``steps`` (rate, subscribers, cpu_us_per_msg per
process and ``total``), cores, loadavg.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from services.lab.trials import free_endpoint  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "zenoh_floor.json"
PAYLOAD_BYTES = 150  # about a Wrench or an Imu message of the stack
TICK = os.sysconf("SC_CLK_TCK")

SESSION = """
import sys, time, zenoh
mode, endpoint = sys.argv[1], sys.argv[2]
c = zenoh.Config()
c.insert_json5("mode", '"%s"' % mode)
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5(("listen" if mode == "router" else "connect") + "/endpoints", '["%s"]' % endpoint)
s = zenoh.open(c)
"""
ROUTER = SESSION + "time.sleep(1e6)\n"
SUBSCRIBER = SESSION + """
sub = s.declare_subscriber("floor/**", lambda sample: sample.payload.to_bytes())
time.sleep(1e6)
"""
PUBLISHER = SESSION + """
rate, seconds = float(sys.argv[3]), float(sys.argv[4])
pub = s.declare_publisher("floor/x", express=True)
payload = b"x" * %d
time.sleep(1.0)  # the subscriptions reach this session
t = time.monotonic()
end = t + seconds
while t < end:
    pub.put(payload)
    t += 1.0 / rate
    wait = t - time.monotonic()
    if wait > 0:
        time.sleep(wait)
""" % PAYLOAD_BYTES


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def measure(rate: float, subscribers: int, seconds: float) -> dict:
    """CPU microseconds per message of each process at ``rate`` messages a second."""
    endpoint = free_endpoint()
    python = [sys.executable, "-c"]
    procs = {"router": subprocess.Popen(python + [ROUTER, "router", endpoint])}
    try:
        time.sleep(0.5)
        for k in range(subscribers):
            procs[f"subscriber{k}"] = subprocess.Popen(python + [SUBSCRIBER, "client", endpoint])
        time.sleep(1.0)
        warmup_s = 2.5  # the publisher's 1 s wait and its first puts
        procs["publisher"] = subprocess.Popen(
            python + [PUBLISHER, "client", endpoint, str(rate), str(seconds + warmup_s + 1.0)])
        time.sleep(warmup_s)
        before = {name: cpu_s(p.pid) for name, p in procs.items()}
        start = time.monotonic()
        time.sleep(seconds)
        after = {name: cpu_s(p.pid) for name, p in procs.items()}
        window = time.monotonic() - start
    finally:
        for p in procs.values():
            p.kill()
            p.wait()
    per_msg = {name: round((after[name] - before[name]) / (window * rate) * 1e6, 1) for name in procs}
    per_msg["total"] = round(sum(per_msg.values()), 1)
    return {"rate": rate, "subscribers": subscribers, "cpu_us_per_msg": per_msg}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rates", type=float, nargs="+", default=[200, 1000, 5000, 20000])
    parser.add_argument("--subscribers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--seconds", type=float, default=8.0)
    args = parser.parse_args()
    steps = []
    for subscribers in args.subscribers:
        for rate in args.rates:
            step = measure(rate, subscribers, args.seconds)
            steps.append(step)
            costs = ", ".join(f"{k} {v:.0f}" for k, v in step["cpu_us_per_msg"].items())
            print(f"{rate:8.0f} msg/s, {subscribers} subscriber(s): CPU us per message: {costs}",
                  flush=True)
    result = {"steps": steps, "payload_bytes": PAYLOAD_BYTES, "seconds": args.seconds,
              "cores": os.cpu_count(), "loadavg": os.getloadavg()}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
