"""`rover viz`: stream the bus live to Rerun (a gRPC server on loopback and/or an .rrd file).

A process of its own, so that the logger stays fast. Subscribes to truth, controller status,
wheel commands and states, the F/T sensors and the faults; the zenoh callbacks only enqueue, one
thread draws (services/viz/view.py), decimated to ``--max-rate`` per stream on the stamps.

The run's mode is the plant's, given with ``--mode`` (`rover up` passes the mode it starts the
plant in; a real rover runs in real time, the default), never guessed from the pace of the data.
A lockstep run is drawn whole however loaded the machine: the feed
(services/viz/feed.py) never drops, and viz drains it before it exits; so does a viz without a
gRPC stream (an .rrd alone). Only in a realtime run with a live stream, to keep it current, a
message that waited more than ``--max-lag`` is not drawn (``stale``) and a full queue drops its
oldest (``queue_overflow``): both counted, reported on ``rover/<id>/fault/viz`` (so drawn on the
view's fault lane) and in viz's last lines. Decimation comes first, on the stamps, so the queue
holds only what is drawn.

At the end the .rrd is compacted (``rerun rrd optimize``: a few large chunks, not one per entity
per flush), so that it opens quickly. The rover is drawn from its file (``--rover``); a message
that does not fit it (another wheel count, an unknown wheel) is counted and reported
(``bus.reject``).

Watch it live with the viewer that ships in the rerun-sdk wheel::

    rerun --connect rerun+http://127.0.0.1:9876/proxy

(or in a browser: ``rerun --serve-web --bind 127.0.0.1 rerun+http://127.0.0.1:9876/proxy``, then
the printed URL; add ``&renderer=webgl`` to it on a machine without a GPU). Or start the viewer
first (``rerun --serve-web --bind 127.0.0.1``, a page open on it) and let viz push to it with
``--viewer rerun+http://127.0.0.1:9876/proxy``: a page opened before the run shows it.
docs/viewer.md.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import rerun as rr

from schemas.messages import ControllerStatus, Fault, Truth, WheelCommand, WheelState, Wrench
from services.bus import Bus, add_bus_args, bus_config_from_args, wait_for_stop
from services.logger import fresh_path
from services.rover import DEFAULT_ROVER, Rover, load_rover
from services.viz.feed import DEFAULT_MAX_LAG_S, LiveFeed
from services.viz.view import Decimator, RerunView, blueprint, heading_range

__all__ = ["configure", "main", "open_recording", "check_port", "PortInUse", "viewer_url", "compact",
           "DEFAULT_PORT", "APPLICATION_ID", "MODES"]

APPLICATION_ID = "rover"
DEFAULT_PORT = 9876
DEFAULT_MAX_RATE_HZ = 50.0
QUEUE_CAPACITY = 20_000
# The recording sends one chunk per entity every FLUSH_TICK_S (Rerun's default is 0.2 s): the web
# viewer without a GPU here fell further behind a live run at 0.2 s and 0.5 s, and kept up at 1 s
# (docs/viewer.md). RERUN_FLUSH_TICK_SECS, if set, wins (0.2 for a smoother view with a GPU).
FLUSH_TICK_S = 1.0
SERVICE = "viz"
MODES = ("realtime", "lockstep")  # the plant's
STOP_TIMEOUT_S = 300.0  # at the end, viz draws what is queued for up to this long, then compacts [s]


def compact(rrd: str | Path) -> tuple[int, int]:
    """Rewrite an .rrd in place with Rerun's compaction (``rerun rrd optimize``, the CLI of the
    rerun-sdk wheel); returns its chunks (before, after). The original stays if it fails."""
    from rerun.chunk import RrdReader

    rrd = Path(rrd)
    before = sum(1 for _ in RrdReader(str(rrd)).stream())
    tmp = rrd.with_name(rrd.name + ".compacting")
    env = dict(os.environ, RERUN_TELEMETRY=os.environ.get("RERUN_TELEMETRY", "0"))
    result = subprocess.run([sys.executable, "-m", "rerun", "rrd", "optimize", str(rrd), "-o", str(tmp)],
                            capture_output=True, text=True, env=env)
    if result.returncode != 0 or not tmp.exists():
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"rerun rrd optimize {rrd}: {result.stderr.strip()[-300:]}")
    os.replace(tmp, rrd)
    return before, sum(1 for _ in RrdReader(str(rrd)).stream())


def viewer_url(port: int, host: str = "127.0.0.1") -> str:
    """The URL a Rerun viewer connects to for a gRPC server on ``host:port``."""
    return f"rerun+http://{host}:{port}/proxy"


class PortInUse(OSError):
    """The gRPC server's port cannot be bound (another process holds it)."""


def check_port(bind_ip: str, port: int) -> None:
    """Raise PortInUse unless ``bind_ip:port`` can be bound and listened on, as Rerun will.

    Rerun's gRPC server binds in a thread of its own and only logs a failure, so a taken
    port would otherwise leave a live stream that nobody can reach.
    """
    with socket.socket(socket.AF_INET6 if ":" in bind_ip else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as tokio's listener does
        try:
            s.bind((bind_ip, port))
            s.listen(1)
        except OSError as exc:
            raise PortInUse(exc.errno, f"cannot serve the Rerun gRPC stream on {bind_ip}:{port}: "
                                       f"{exc.strerror or exc}") from exc


def open_recording(rrd: str | Path | None = None, port: int | None = None, bind_ip: str = "127.0.0.1",
                   recording_id: str | None = None, rover: Rover | None = None,
                   heading: tuple[float, float] | None = None, viewer: str | None = None) -> rr.RecordingStream:
    """A recording streaming to an .rrd file and/or a gRPC server of its own (``port``) and/or a
    running viewer or proxy (``viewer``, its ``rerun+http://.../proxy`` URL), with the default
    blueprint (for ``rover``: its name in the 3D view's title; ``heading``: the heading plot's y
    range [deg], services.viz.view.heading_range).

    Creates the .rrd file's directory; raises PortInUse if the gRPC port is taken.
    """
    if port is None and not rrd and not viewer:
        raise ValueError("nowhere to stream: give a gRPC port, a viewer's URL and/or an .rrd path")
    if port is not None:
        check_port(bind_ip, port)
    batcher = None if "RERUN_FLUSH_TICK_SECS" in os.environ else rr.ChunkBatcherConfig(flush_tick=FLUSH_TICK_S)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, batcher_config=batcher)
    sinks = []
    if port is not None:
        sinks.append(rr.GrpcServerSink(bind_ip=bind_ip, port=port))
    if viewer:
        sinks.append(rr.GrpcSink(url=viewer))
    if rrd:
        Path(rrd).parent.mkdir(parents=True, exist_ok=True)  # rr.FileSink does not
        sinks.append(rr.FileSink(str(rrd)))
    rec.set_sinks(*sinks, default_blueprint=blueprint(rover, heading))
    return rec


def configure(parser: argparse.ArgumentParser) -> None:
    parser.epilog = f"watch live: rerun --connect {viewer_url(DEFAULT_PORT)} (with the port given)"
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"port of the Rerun gRPC server, on --bind (default {DEFAULT_PORT})")
    parser.add_argument("--bind", default="127.0.0.1", help="address of the gRPC server (default 127.0.0.1)")
    parser.add_argument("--no-grpc", action="store_true", help="no gRPC server (only --rrd, --viewer)")
    parser.add_argument("--viewer", metavar="URL",
                        help="push the recording to this running Rerun viewer or proxy, e.g. `rerun --serve-web "
                             "--bind 127.0.0.1` at rerun+http://127.0.0.1:9876/proxy: a page open on it before the "
                             "run shows it (instead of a gRPC server of viz's own)")
    parser.add_argument("--rrd", metavar="PATH", help="also write the recording to this .rrd file")
    parser.add_argument("--max-rate", type=float, default=DEFAULT_MAX_RATE_HZ, metavar="HZ",
                        help=f"draw each stream at most this often in sim time, 0 = all (default {DEFAULT_MAX_RATE_HZ:g})")
    parser.add_argument("--max-lag", type=float, default=DEFAULT_MAX_LAG_S, metavar="S",
                        help=f"in a realtime run, do not draw a message that waited longer than this: the view "
                             f"stays current (0 = draw all however late; default {DEFAULT_MAX_LAG_S:g})")
    parser.add_argument("--mode", choices=MODES, default="realtime",
                        help="the run's mode, the plant's (`rover up` passes it; default realtime, as a real "
                             "rover runs): a lockstep run is never thinned")
    parser.add_argument("--v-ref", type=float, dest="v_ref",
                        help="the controller's reference speed drawn [m/s] (default: the controller file's)")
    parser.add_argument("--controller-config", default="controller.toml", metavar="FILE",
                        help="the controller file whose v_ref and theta_db are drawn (default configs/controller.toml)")
    parser.add_argument("--no-compact", action="store_true", help="leave the .rrd as written (no compaction)")
    parser.add_argument("--recording-id", help="Rerun recording id (default: rover id and start time)")
    parser.add_argument("--rover", default=DEFAULT_ROVER, metavar="FILE",
                        help=f"rover file the view draws (body, wheels; default configs/{DEFAULT_ROVER})")
    parser.add_argument("--scenario", metavar="FILE",
                        help="scenario whose terrain (soil patches, height contours) and path the "
                             "view draws, the lateral plot then the error against the path")
    add_bus_args(parser)


def main(args: argparse.Namespace) -> int:
    port = None if args.no_grpc or args.viewer else args.port
    config = bus_config_from_args(args)
    rover = load_rover(args.rover)  # a bad rover file: a ConfigError before anything is opened
    from services.controller.node import config_for

    controller = config_for(v_ref=args.v_ref, config=args.controller_config, rover=rover)
    scenario = None
    if args.scenario:  # the scenario's ground and path (issue 16)
        from services.plant.scenario import load_scenario

        scenario = load_scenario(args.scenario)
    rrd = fresh_path(args.rrd) if args.rrd else None  # never over an earlier recording
    try:
        rec = open_recording(rrd, port, args.bind,
                             args.recording_id or f"{config.rover_id}-{time.strftime('%Y%m%d-%H%M%S')}", rover,
                             heading_range(controller, scenario), args.viewer)
    except PortInUse as exc:
        print(f"viz: {exc.strerror}", file=sys.stderr, flush=True)
        return 1
    with Bus(config, SERVICE) as bus:
        decimator = Decimator(args.max_rate)  # before the queue: it holds only what is drawn
        view = RerunView(rec, rover, on_reject=lambda code, reason: bus.reject(code, reason),
                         scenario=scenario, controller=controller)

        def on_drops(stale: int, overflow: int, final: bool) -> None:
            if stale:
                bus.fault("stale", f"{stale} messages not drawn: more than {args.max_lag:g} s behind the bus "
                                   f"(the view keeps the newest)", count=stale, force=final)
            if overflow:
                bus.fault("queue_overflow", f"{overflow} messages not drawn: the queue was full (oldest dropped)",
                          count=overflow, force=final)

        live = port is not None or bool(args.viewer)  # only a live stream may drop: an .rrd alone is drawn whole
        worker = LiveFeed(view.log, QUEUE_CAPACITY, args.max_lag, "rerun", on_drops=on_drops,
                          realtime=live and args.mode == "realtime",
                          on_error=lambda exc: bus.fault("draw", f"{type(exc).__name__}: {exc}", count=worker.errors))
        def enqueue(message, _key: str) -> None:
            if decimator.keep(message):
                worker.put(message)

        t0 = time.monotonic()
        worker.start()
        k = bus.keys
        for key, type_ in ((k.truth, Truth), (k.controller_status, ControllerStatus),
                           (k.cmd_wheels, WheelCommand), (k.state_wheels, WheelState), (k.ft_all, Wrench),
                           (k.fault_all, Fault)):
            bus.subscribe(key, type_, enqueue)
        bus.alive()
        where = [f"gRPC {viewer_url(port, args.bind)}"] if port is not None else []
        where += [f"the viewer at {args.viewer}"] if args.viewer else []
        where += [f"file {rrd}"] if rrd else []
        print(f"viz: drawing {k.root} into {' and '.join(where)}", flush=True)
        if port is not None:
            print(f"viz: watch live with: rerun --connect {viewer_url(port, args.bind)}", flush=True)
        try:
            wait_for_stop()
        finally:
            worker.stop(STOP_TIMEOUT_S)
            if worker.backlog:
                print(f"viz: {worker.backlog} messages still queued after {STOP_TIMEOUT_S:g} s: not drawn",
                      file=sys.stderr, flush=True)
    rec.flush()
    rec.disconnect()
    wall = max(time.monotonic() - t0, 1e-9)
    not_drawn = sum(view.rejected.values())
    print(f"viz: {args.mode} run: drew {worker.received - worker.dropped - not_drawn} of "
          f"{worker.received + decimator.skipped} messages (decimated {decimator.skipped}, dropped "
          f"{worker.dropped}: {worker.stale} stale, {worker.overflow} overflow; rejected {not_drawn}; "
          f"{view.faults} faults drawn)", flush=True)
    print(f"viz: {view.calls} Rerun log calls, {view.calls / wall:.0f} per s over {wall:.1f} s; "
          f"longest wait in the feed {worker.max_wait_s * 1e3:.0f} ms, largest backlog {worker.max_backlog}",
          flush=True)
    if rrd and not args.no_compact:
        try:
            before, after = compact(rrd)
            print(f"viz: {rrd} compacted: {before} chunks -> {after}", flush=True)
        except (RuntimeError, OSError) as exc:
            print(f"viz: {exc} (the .rrd is left as written)", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    from services.cli import main as cli_main
    sys.exit(cli_main(["viz", *sys.argv[1:]]))
