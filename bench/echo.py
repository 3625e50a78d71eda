"""A bare zenoh echo: the floor that bench/latency.py compares the controller against.

With ``--pong ""`` it only receives (bench/footprint.py: the CPU of a bare subscriber of the
IMU stream beside the controller's).

It imports zenoh directly on purpose: it is the baseline, not part of the stack.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading

import zenoh


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect")
    parser.add_argument("--zenoh-config", help="a Zenoh JSON5 file (e.g. TLS: bench/latency.py --secure)")
    parser.add_argument("--ping", default="bench/ping")
    parser.add_argument("--pong", default="bench/pong")
    args = parser.parse_args()
    cfg = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if args.connect:
        cfg.insert_json5("connect/endpoints", json.dumps([args.connect]))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    with zenoh.open(cfg) as session:
        if args.pong:
            pong = session.declare_publisher(args.pong, congestion_control=zenoh.CongestionControl.BLOCK,
                                             express=True)
            sub = session.declare_subscriber(args.ping, lambda s: pong.put(s.payload.to_bytes()))
        else:
            sub = session.declare_subscriber(args.ping, lambda s: s.payload.to_bytes())
        token = session.liveliness().declare_token("bench/alive/echo")  # noqa: F841 (held)
        stop.wait()
        sub.undeclare()


if __name__ == "__main__":
    main()
