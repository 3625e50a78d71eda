"""`rover replay LOG.mcap`: play a log back onto the bus, or convert it into an .rrd.

Onto the bus, every message is published on its original key as MessagePack re-encoded from
the stored message (an undecodable one as the bytes that were received), in log-time order,
paced by the log's receive times (``--speed``, 1.0 = real time) or as fast as the bus takes
them (``--fast``; publishers block rather than drop). ``--keys`` keeps only keys matching
zenoh-style patterns, e.g. ``--keys 'rover/ex1/imu'`` to drive a live controller.

``--rrd OUT`` draws the log into a Rerun file instead (services/viz/view.py), exactly as
`rover viz` draws it live, for the rover of ``--rover FILE`` (the run's rover file; default
configs/rovers/ex1.toml).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Iterable

from services.bus import Bus, add_bus_args, bus_config_from_args
from services.logger import written_whole
from services.logger.mcaplog import read_log
from services.rover import DEFAULT_ROVER, Rover, load_rover
from services.viz.view import RerunView

__all__ = ["configure", "main", "replay_to_bus", "replay_keys", "replay_to_rrd"]

SERVICE = "replay"


def replay_to_bus(path: str | Path, bus: Bus, patterns: Iterable[str] | None = None,
                  speed: float | None = 1.0, stop=None) -> int:
    """Publish the log's messages (on keys matching ``patterns``, all if None) onto ``bus``.

    ``speed`` scales the receive-time gaps (2.0 = twice as fast); None publishes as fast as
    possible. ``stop`` (a threading.Event) ends early. Returns the number published.
    """
    publishers = {}
    n = 0
    t0_wall = t0_log = None
    for m in read_log(path, patterns):
        if stop is not None and stop.is_set():
            break
        if speed is not None:
            if t0_log is None:
                t0_wall, t0_log = time.monotonic(), m.log_time_ns
            delay = (m.log_time_ns - t0_log) * 1e-9 / speed - (time.monotonic() - t0_wall)
            if delay > 0:
                time.sleep(delay)
        pub = publishers.get(m.key)
        if pub is None:
            pub = publishers[m.key] = bus.publisher(m.key, reliable_block=True)
        pub.put_raw(m.payload())
        n += 1
    return n


def replay_keys(path: str | Path, bus: Bus, *patterns: str) -> int:
    """Replay only the keys matching ``patterns`` at full speed (e.g. the IMU into a fresh
    controller: ``replay_keys(log, bus, bus.keys.imu)``); returns the number published."""
    return replay_to_bus(path, bus, patterns or None, speed=None)


def replay_to_rrd(path: str | Path, rrd: str | Path, patterns: Iterable[str] | None = None,
                  max_rate_hz: float = 0.0, recording_id: str | None = None,
                  rover: Rover | str | Path = DEFAULT_ROVER, scenario=None) -> RerunView:
    """Draw the log of ``rover`` (a Rover or its file) into an .rrd file; returns the view
    (its ``counts`` per entity, ``rejected`` the messages that did not fit the rover)."""
    from services.controller.node import config_for
    from services.viz.node import open_recording
    from services.viz.view import heading_range

    if not isinstance(rover, Rover):
        rover = load_rover(rover)
    controller = config_for(rover=rover)  # the controller file's theta_db, as `rover viz` draws it
    rec = open_recording(str(rrd), None, recording_id=recording_id or Path(path).stem, rover=rover,
                         heading=heading_range(controller, scenario))
    view = RerunView(rec, rover, max_rate_hz, scenario=scenario, controller=controller)  # scenario: its terrain and path
    for m in read_log(path, patterns):
        if m.message is not None:
            view.log(m.message)
    rec.flush()
    rec.disconnect()
    return view


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="an MCAP log of `rover logger` (`rover log recover` a truncated one)")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="playback speed, 1.0 = real time (default)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    parser.add_argument("--keys", action="append", metavar="PATTERN",
                        help="only keys matching this zenoh-style pattern (repeatable), e.g. rover/ex1/imu")
    parser.add_argument("--rrd", metavar="OUT", help="draw the log into this .rrd file instead of the bus")
    parser.add_argument("--max-rate", type=float, default=0.0, metavar="HZ",
                        help="with --rrd: draw each stream at most this often in sim time (default 0 = all)")
    parser.add_argument("--rover", default=DEFAULT_ROVER, metavar="FILE",
                        help=f"with --rrd: the run's rover file, drawn as `rover viz` draws it "
                             f"(default configs/{DEFAULT_ROVER})")
    parser.add_argument("--scenario", metavar="FILE",
                        help="with --rrd: the run's scenario, whose terrain and path are drawn as "
                             "`rover viz --scenario` draws them")
    parser.add_argument("--wait-for", action="append", metavar="SERVICE", default=[],
                        help="wait for this service's liveliness token before publishing (repeatable)")
    add_bus_args(parser)


def main(args: argparse.Namespace) -> int:
    if args.rrd:
        rover = load_rover(args.rover)  # a bad file: a ConfigError before the .rrd is opened
        scenario = None
        if args.scenario:
            from services.plant.scenario import load_scenario
            scenario = load_scenario(args.scenario)
        with written_whole(args.rrd) as partial:  # a bad log leaves no partial .rrd
            view = replay_to_rrd(args.log, partial, args.keys, args.max_rate, rover=rover,
                                 scenario=scenario)
        rejected = "".join(f", {n} not drawn ({code}: not rover {rover.name}'s)"
                           for code, n in sorted(view.rejected.items()))
        print(f"replay: {sum(view.counts.values())} samples on {len(view.counts)} entities "
              f"into {args.rrd} (decimated {view.skipped}{rejected})")
        from services.viz.node import compact

        before, after = compact(args.rrd)  # opens quickly in the viewer (docs/viewer.md)
        print(f"replay: {args.rrd} compacted: {before} chunks -> {after}")
        return 0
    if args.speed <= 0:
        print("rover replay: --speed must be > 0", file=sys.stderr)
        return 2
    with Bus(bus_config_from_args(args), SERVICE) as bus:
        bus.alive()
        if args.wait_for and not bus.wait_alive(set(args.wait_for), 30.0):
            print(f"rover replay: {args.wait_for} not alive after 30 s", file=sys.stderr)
            return 1
        t0 = time.monotonic()
        n = replay_to_bus(args.log, bus, args.keys, None if args.fast else args.speed)
        elapsed = time.monotonic() - t0
    print(f"replay: published {n} messages in {elapsed:.3f} s")
    return 0


if __name__ == "__main__":
    from services.cli import main as cli_main
    sys.exit(cli_main(["replay", *sys.argv[1:]]))
