"""`rover up`: the whole simulation in one command.

Starts the router and waits until its port accepts connections, then logger, sensors,
controller (and the Rerun viewer feed, `rover viz`; with ``--foxglove`` the live Foxglove
connection, `rover foxglove`), waits until each holds its liveliness
token, then starts the plant; stops them all cleanly at the end of the scenario or on
Ctrl-C, and prints a one-screen summary (with the logger's drop count). Exits non-zero,
naming the service on stderr, if any of them dies or fails to stop cleanly (130 after a
clean Ctrl-C).

``--zenoh-config DIR`` runs the same stack on the secured configs of `rover keys init --for
sim DIR`: every service on its identity's ``DIR/<identity>.json5`` (`rover up` itself reads
on ``ground.json5``), all connecting to the router's loopback endpoint of ``DIR/router.json5``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

from typing import NamedTuple

from schemas.messages import ControllerStatus, Fault, Truth, WheelCommand
from services.bus import Bus, BusConfig
from services.cli import PARENT_PID_ENV
from services.config import ConfigError, config_path, load_config, override
from services.controller.core import ControllerConfig
from services.controller.laws import LAWS
from services.controller.node import config_for
from services.faultlog import FaultLog
from services.logger import fresh_path
from services.logger.node import STOP_TIMEOUT_S as LOGGER_STOP_TIMEOUT_S
from services.viz.node import STOP_TIMEOUT_S as VIZ_STOP_TIMEOUT_S
from services.plant.params import load_vehicle
from services.plant.scenario import (DEFAULT_SCENARIO, Scenario, has_path,
                                     load_scenario, tick_steps)
from services.rover import Rover, load_rover
from services.sensors.config import SensorsConfig, check_imu_rate
from services.summary import RunRecorder, format_summary

__all__ = ["RunPlan", "plan_run", "service_commands", "Stack", "ServiceDied", "configure", "main"]

CONTROLLER_FILE = "controller.toml"  # what `rover controller` and a lockstep `rover plant` read
SENSORS_FILE = "sensors.toml"  # what `rover sensors` reads

START_ORDER = ("router", "logger", "viz", "foxglove", "sensors", "groundtruth", "controller", "plant")


ROUTER_TIMEOUT_S = 10.0  # the router's port must accept a connection within this [s]
# Exit codes of a service stopped by our own signal: 0, killed by it, or Python's 128 + signal
STOPPED_BY_SIGNAL = {0} | {c for sig in (signal.SIGINT, signal.SIGTERM) for c in (-sig, 128 + sig)}


class ServiceDied(RuntimeError):
    """A service of the stack failed: it exited, or ``reason`` (it did not come up, ...)."""

    def __init__(self, service: str, code: int | None, tail: str = "", reason: str | None = None):
        what = reason or f"exited with code {code}"
        super().__init__(f"{service} {what}" + (f":\n{tail}" if tail else ""))
        self.service = service
        self.code = code


class RunPlan(NamedTuple):
    """What one simulated run will be, with every config file checked against the others."""

    scenario: Scenario
    rover_file: str  # as given (a path, or a name under configs/)
    rover: Rover
    controller: ControllerConfig


def plan_run(scenario_file: str = DEFAULT_SCENARIO, rover_file: str | None = None,
             controller: str | None = None, v_ref: float | None = None,
             distance_m: float | None = None) -> RunPlan:
    """Load and cross-check the files of a run before anything starts.

    The rover is ``rover_file`` or the scenario's; v_ref and the control rate are the
    controller file's unless overridden. A ConfigError names the file and field, or both files
    and fields where two must agree: v_ref against the rover's top speed, the scenario's truth
    rate and the sensors' IMU rate against the control rate.
    """
    scenario = override(load_scenario(scenario_file), distance_m=distance_m)
    rover_file = rover_file or scenario.rover
    rover = load_rover(rover_file)
    load_vehicle(rover_file)  # the simulator's sections of the rover file, too
    config = config_for(controller, v_ref, CONTROLLER_FILE, rover_file)
    controller_file = config_path(CONTROLLER_FILE)
    if config.v_ref <= 0:  # the run ends on distance: it would stand still to its time limit
        origin = "command line: --v-ref" if v_ref is not None else f"{controller_file} [controller] v_ref"
        raise ConfigError(f"{origin} {config.v_ref:g}: a run needs a speed above 0 m/s "
                          f"(at least v_min {config.v_min:g})")
    tick_steps(scenario.truth_rate_hz, config.rate_hz, str(config_path(scenario_file)), str(controller_file))
    sensors = load_config(SENSORS_FILE, SensorsConfig)
    check_imu_rate(sensors.imu.rate_hz, config.rate_hz, config_path(SENSORS_FILE), controller_file)
    return RunPlan(scenario, rover_file, rover, config)


def service_commands(endpoint: str, scenario: str, mode: str, controller: str,
                     v_ref: float | None, seed: int, mcap: str, rrd: str | None = None,
                     grpc_port: int | None = None, rover_id: str = "ex1",
                     rover: str = "rovers/ex1.toml", distance_m: float | None = None,
                     run_name: str | None = None, foxglove_port: int | None = None,
                     serve: bool = False, zenoh_dir: str | None = None,
                     viewer: str | None = None) -> dict[str, list[str]]:
    """The `rover ...` argument lists of every service of one simulated run.

    Every service that knows the rover is given the same rover file; v_ref (None: the
    controller file's) goes to the controller, which runs on it, and to viz, which draws it; a
    scenario with a path goes to the controller too (it follows the path, issue 16), every
    scenario to viz (it sizes the ground to the path and draws the terrain). docker-compose.yml runs
    the same commands (with the router reached by its service name). With ``serve`` (a
    campaign's lane, services.runs) the logger and the lockstep plant stay up and take each
    run from a RunRequest: the logger has no file of its own (``mcap`` unused). ``zenoh_dir``:
    each service on its identity's config there (`rover keys init --for sim`). ``viewer``: viz
    pushes to that running Rerun viewer's URL instead of serving ``grpc_port``.
    """
    rover_ids = ["--rover-id", rover_id] if rover_id != "ex1" else []
    bus = ["--connect", endpoint, *rover_ids]
    speed = [] if v_ref is None else ["--v-ref", str(v_ref)]
    distance = [] if distance_m is None else ["--distance", str(distance_m)]
    commands = {
        "router": ["router", "--listen", endpoint, *rover_ids],
        "logger": ["logger", *(["--serve"] if serve else ["--out", mcap]),
                   *(["--run", run_name] if run_name else []), "--rover", rover, *bus],
        "sensors": ["sensors", "--backend", "sim", "--seed", str(seed), "--rover", rover, *bus],
        "groundtruth": ["groundtruth", "--backend", "sim", "--seed", str(seed), *bus],
        "controller": ["controller", "--mode", controller, *speed, "--rover", rover, *bus],
        "plant": ["plant", "--mode", mode, "--scenario", scenario, "--rover", rover, *distance,
                  "--seed", str(seed), "--wait-for", "sensors,controller,logger", *bus],
    }
    if has_path(scenario):
        commands["controller"] += ["--scenario", scenario]
    if mode == "lockstep":
        # Peers talk to each other directly (gossip through the router), saving a router
        # hop on each leg of the loop; wall-clock watchdogs must not fire on a slow tick.
        peer = ["--bus-mode", "peer", "--listen", "tcp/127.0.0.1:0"]
        for name in ("logger", "sensors", "groundtruth", "controller", "plant"):
            commands[name] += peer
        commands["controller"] += ["--imu-timeout-s", "5"]
        if serve:
            commands["plant"] += ["--serve"]
    if rrd or grpc_port or viewer:
        live = ["--viewer", viewer] if viewer else ["--port", str(grpc_port)] if grpc_port else ["--no-grpc"]
        commands["viz"] = ["viz", *live,
                           *(["--rrd", rrd] if rrd else []), "--rover", rover, "--scenario", scenario,
                           "--mode", mode, *speed, *bus]  # the plant's mode: a lockstep run is drawn whole
        if mode == "lockstep":  # a peer too: the router drops what a slow reader cannot take (issue 22)
            commands["viz"] += peer
    if foxglove_port is not None:
        commands["foxglove"] = ["foxglove", "--port", str(foxglove_port), "--rover", rover, *bus]
    if zenoh_dir:
        for name in commands:  # each service is its own identity
            commands[name] += ["--zenoh-config", str(Path(zenoh_dir) / f"{name}.json5")]
    return commands


def secured_endpoint(zenoh_dir: str) -> str:
    """The router's loopback endpoint in ``DIR/router.json5`` (`rover keys init --for sim`);
    a ConfigError naming the file when the directory is not a simulation's keys."""
    from services.keys import TARGETS
    directory = Path(zenoh_dir)
    missing = [f"{n}.json5" for n in ("router", *TARGETS["sim"]) if not (directory / f"{n}.json5").is_file()]
    if missing:
        raise ConfigError(f"{directory}: no {', '.join(missing)}: --zenoh-config takes the directory "
                          "of `rover keys init --for sim DIR` (a real rover's keys have no plant)")
    try:
        text = "".join(line for line in (directory / "router.json5").read_text().splitlines(True)
                       if not line.lstrip().startswith("//"))  # keys init writes comments, then JSON
        endpoints = json.loads(text)["listen"]["endpoints"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{directory / 'router.json5'}: listen.endpoints: not readable ({exc})") from None
    local = [e for e in endpoints if e.startswith("tls/127.0.0.1:")]
    if not local:
        raise ConfigError(f"{directory / 'router.json5'}: listen.endpoints: no tls/127.0.0.1:PORT endpoint")
    return local[0]


class Interrupt:
    """Set by SIGINT or SIGTERM, any number of them, in any order.

    A signal handler only counts (no lock: ``threading.Event.set`` in a handler deadlocks when
    a second signal arrives inside the first handler). The first signal stops the stack
    cleanly; a later one makes the stop kill what has not exited yet.
    """

    def __init__(self):
        self.signals = 0

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        self.signals += 1

    def is_set(self) -> bool:
        return self.signals > 0

    @property
    def hurry(self) -> bool:
        """A second signal: stop without waiting."""
        return self.signals > 1


class Stack:
    """The processes of one run, started in order and always stopped.

    Each service runs in its own session (a terminal's Ctrl-C reaches only `rover up`, which
    stops them in order) and is told our pid, so it stops itself if `rover up` is killed.
    """

    def __init__(self, commands: dict[str, list[str]], log_dir: Path,
                 interrupt: Interrupt | None = None):
        self.commands = commands
        self.log_dir = log_dir
        self.interrupt = interrupt
        self.procs: dict[str, subprocess.Popen] = {}
        self.failures: list[ServiceDied] = []  # found by stop()
        self.killed: list[str] = []  # killed by stop() on a second signal, in stopping order
        self._stopped: set[str] = set()

    def start(self, name: str) -> None:
        log = (self.log_dir / f"{name}.log").open("w")
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_PID_ENV: str(os.getpid())})
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *self.commands[name]],
            stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def check(self) -> None:
        """Raise ServiceDied if a service other than a finished plant has exited."""
        for name, proc in self.procs.items():
            code = proc.poll()
            if code is not None and not (name == "plant" and code == 0):
                raise ServiceDied(name, code, self.tail(name))

    def tail(self, name: str, lines: int = 5) -> str:
        path = self.log_dir / f"{name}.log"
        return "\n".join(path.read_text().splitlines()[-lines:]) if path.exists() else ""

    def wait_port(self, name: str, host: str, port: int, timeout_s: float = ROUTER_TIMEOUT_S,
                  interrupted: Interrupt | None = None) -> None:
        """Block until ``host:port`` accepts a TCP connection (service ``name`` is listening).

        Raises ServiceDied if ``name`` exits meanwhile or the port still refuses after
        ``timeout_s``; returns early if ``interrupted`` is set.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            self.check()
            if interrupted is not None and interrupted.is_set():
                return
            try:
                with socket.create_connection((host, port), timeout=0.2):
                    return
            except OSError as exc:
                if time.monotonic() > deadline:
                    raise ServiceDied(name, None, self.tail(name),
                                      f"did not accept connections on {host}:{port} within "
                                      f"{timeout_s:g} s ({exc})") from None
                time.sleep(0.02)

    def stop(self, timeout_s: float = 10.0) -> list[ServiceDied]:
        """SIGINT to every service, the router last; SIGKILL what does not stop.

        Returns the failures, in stopping order: a service that exited non-zero (on its own,
        or on our SIGINT other than by the signal itself) or had to be killed. After a second
        signal (``interrupt.hurry``) what is still running is killed at once, and that is no
        failure (``killed`` names them). Stopping again returns the same list.
        """
        for name in reversed([n for n in START_ORDER if n in self.procs]):
            if name in self._stopped:
                continue
            self._stopped.add(name)
            proc = self.procs[name]
            signalled = proc.poll() is None
            if signalled:
                proc.send_signal(signal.SIGINT)
                # the logger writes its queue for up to its stop timeout, then its index; viz draws
                # its queue (a lockstep run is never thinned) and compacts the .rrd: wait for them
                drains = {"logger": LOGGER_STOP_TIMEOUT_S, "viz": VIZ_STOP_TIMEOUT_S}
                wait_s = max(timeout_s, drains[name] + 10.0) if name in drains else timeout_s
                try:
                    self._wait(proc, wait_s)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                    if self.hurried:  # a forced stop the user asked for: no failure
                        self.killed.append(name)
                        continue
                    self.failures.append(ServiceDied(name, proc.returncode, self.tail(name),
                                                     f"did not stop within {wait_s:g} s of SIGINT "
                                                     "and was killed"))
                    continue
            code = proc.returncode
            if code != 0 and not (signalled and code in STOPPED_BY_SIGNAL):
                self.failures.append(ServiceDied(name, code, self.tail(name)))
        return list(self.failures)

    @property
    def hurried(self) -> bool:
        """A second signal came: stop() kills what has not exited yet."""
        return self.interrupt is not None and self.interrupt.hurry

    def _wait(self, proc: subprocess.Popen, timeout_s: float) -> None:
        """Wait for ``proc`` up to ``timeout_s``, in short slices so that a second signal
        (``interrupt.hurry``) ends the wait at once; TimeoutExpired if it is still running."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                proc.wait(min(0.1, max(0.0, deadline - time.monotonic())))
                return
            except subprocess.TimeoutExpired:
                if time.monotonic() >= deadline or self.hurried:
                    raise


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO,
                        help=f"scenario TOML (default configs/{DEFAULT_SCENARIO}: the paper's setup)")
    parser.add_argument("--mode", choices=["realtime", "lockstep"], default="realtime",
                        help="realtime: the plant paced to the wall clock (default); lockstep: "
                             "as fast as the processes allow, deterministic for a seed")
    parser.add_argument("--controller", choices=list(LAWS), default="decel",
                        help="the controller law (default decel, the paper's)")
    parser.add_argument("--rover", help="rover file (default: the scenario's, configs/rovers/ex1.toml)")
    parser.add_argument("--v-ref", type=float, dest="v_ref",
                        help="reference speed [m/s] (default: configs/controller.toml's)")
    parser.add_argument("--distance", type=float, dest="distance_m",
                        help="end the run after this much travelled path [m] (default: the scenario's)")
    parser.add_argument("--seed", type=int, help="override the scenario's seed")
    parser.add_argument("--run-name", help="name of the run (default <scenario>-<controller>-<time>)")
    parser.add_argument("--runs-dir", default="runs", help="where runs are written (default ./runs)")
    parser.add_argument("--port", type=int, default=0,
                        help="router port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--grpc-port", type=int, default=9876,
                        help="Rerun gRPC port for the live viewer (0: no live stream)")
    parser.add_argument("--viewer", metavar="URL",
                        help="push the live stream to this running Rerun viewer (e.g. `rerun --serve-web --bind "
                             "127.0.0.1`: rerun+http://127.0.0.1:9876/proxy) instead of serving --grpc-port")
    parser.add_argument("--no-viz", action="store_true", help="no Rerun stream and no .rrd file")
    parser.add_argument("--foxglove", action="store_true",
                        help="serve the run live to Foxglove (rover foxglove, ws://127.0.0.1:FOXGLOVE_PORT)")
    parser.add_argument("--foxglove-port", type=int, default=8765,
                        help="port of the Foxglove WebSocket server with --foxglove (default 8765)")
    parser.add_argument("--zenoh-config", metavar="DIR",
                        help="run every service on the secured configs of `rover keys init --for sim DIR` "
                             "(realtime only; the router's port is the one in DIR/router.json5)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _check_free(port: int, option: str, hint: str) -> None:
    """ConfigError naming ``option`` if ``port`` on 127.0.0.1 is taken (another stack, an
    open viewer); checked before anything starts, so a refused run leaves nothing behind."""
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise ConfigError(f"command line: {option} {port}: {exc.strerror}; {hint}") from None


def main(args: argparse.Namespace) -> int:
    if args.seed is not None and args.seed < 0:  # refused here, not by a service once started
        raise ConfigError(f"command line: --seed {args.seed}: seeds are >= 0")
    plan = plan_run(args.scenario, args.rover, args.controller, args.v_ref, args.distance_m)
    scenario = plan.scenario
    secured = secured_endpoint(args.zenoh_config) if args.zenoh_config else None
    if secured and args.mode == "lockstep":
        raise ConfigError("command line: --zenoh-config with --mode lockstep: lockstep runs the services "
                          "as peers that talk past the secured router; use --mode realtime")
    if secured and args.port:
        raise ConfigError(f"command line: --port with --zenoh-config: the router listens where "
                          f"{args.zenoh_config}/router.json5 says ({secured})")
    if secured:
        _check_free(int(secured.rsplit(":", 1)[1]), f"{args.zenoh_config}/router.json5 port",
                    "another secured router may be running there")
    if args.port:  # else our router fails and the services join another's bus
        _check_free(args.port, "--port", "another router may be running there (omit --port to "
                    "use a free one)")
    if not args.no_viz and args.grpc_port and not args.viewer:
        _check_free(args.grpc_port, "--grpc-port", "another `rover up` or a Rerun viewer serving "
                    "there? (--grpc-port 0: only the .rrd; --no-viz: neither)")
    if args.foxglove:
        _check_free(args.foxglove_port, "--foxglove-port", "another `rover foxglove` or Foxglove bridge "
                    "serving there? (give another --foxglove-port)")
    seed = scenario.seed if args.seed is None else args.seed
    name = args.run_name or f"{scenario.name}-{args.controller}-{datetime.now():%Y%m%d-%H%M%S}"
    while True:  # a reused --run-name gets name.1, name.2, ...
        run_dir = fresh_path(Path(args.runs_dir) / name, numbered_suffix=False)
        try:
            run_dir.mkdir(parents=True)
            break
        except FileExistsError:  # another run took it meanwhile
            continue
    port = int(secured.rsplit(":", 1)[1]) if secured else args.port or _free_port()
    endpoint = secured or f"tcp/127.0.0.1:{port}"
    mcap = run_dir / "run.mcap"
    rrd = None if args.no_viz else str(run_dir / "run.rrd")
    grpc = None if args.no_viz or not args.grpc_port or args.viewer else args.grpc_port
    commands = service_commands(endpoint, args.scenario, args.mode, args.controller, args.v_ref,
                                seed, str(mcap), rrd, grpc, rover=plan.rover_file,
                                distance_m=args.distance_m, run_name=run_dir.name,
                                foxglove_port=args.foxglove_port if args.foxglove else None,
                                zenoh_dir=args.zenoh_config, viewer=None if args.no_viz else args.viewer)
    interrupted = Interrupt()
    interrupted.install()
    stack = Stack(commands, run_dir, interrupted)
    recorder = RunRecorder()
    faults = FaultLog()
    print(f"rover up: {scenario.name}, rover {plan.rover.name} ({plan.rover.count} wheels), "
          f"{args.controller} control, v_ref {plan.controller.v_ref} m/s, {args.mode}; "
          f"run directory {run_dir}", flush=True)
    failures: list[ServiceDied] = []
    try:
        stack.start("router")
        stack.wait_port("router", "127.0.0.1", port, ROUTER_TIMEOUT_S, interrupted)
        if not interrupted.is_set():
            _run(stack, endpoint, recorder, faults, interrupted, grpc,
                 args.foxglove_port if args.foxglove else None,
                 str(Path(args.zenoh_config) / "ground.json5") if secured else None)
    except ServiceDied as died:
        failures.append(died)
    finally:
        failed = {f.service for f in failures}
        failures += [f for f in stack.stop() if f.service not in failed]
    if recorder.truths:
        print(format_summary(recorder.summary(plan.rover, plan.controller.psi_ref), str(mcap),
                             curved_path=scenario.path.given), flush=True)
        if scenario.path.given:  # the error against the path, not against Y = 0
            from services.controller.guidance import Path as RefPath
            from services.tracking import format_tracking, tracking

            print(format_tracking(tracking(RefPath.from_spec(scenario.path), recorder.truths,
                                           recorder.commands, plan.controller.v_ref)), flush=True)
        print("\n".join(faults.lines()), flush=True)
    logged = _logger_report(stack.tail("logger", 20))
    if logged:
        print(f"logger: {logged[0]} messages recorded, {logged[1]} dropped, {logged[2]} lost on the way "
              "(holes in the publishers' seq)", flush=True)
        if logged[1]:
            print(f"rover up: the logger dropped {logged[1]} messages (see {run_dir / 'logger.log'})",
                  file=sys.stderr, flush=True)
    if stack.killed:
        print(f"rover up: forced stop (second signal): killed {', '.join(stack.killed)}",
              file=sys.stderr, flush=True)
    if not logged and mcap.exists():  # the logger never finished its file
        print(f"log: {mcap} is truncated (the logger did not finish it): "
              f"`rover log recover {mcap} FIXED.mcap` rewrites what is readable", flush=True)
    if rrd and Path(rrd).exists():
        # a viewer on a file serves gRPC itself: not on the port `rover up` streams on
        print(f"recording for the viewer: rerun --port {(args.grpc_port or 9876) + 1} {rrd}",
              flush=True)
    for failure in failures:
        print(f"rover up: service {failure}", file=sys.stderr, flush=True)
    if failures:
        names = ", ".join(dict.fromkeys(f.service for f in failures))
        print(f"rover up: FAILED ({names}); service logs in {run_dir}", file=sys.stderr, flush=True)
        return 1
    return 130 if interrupted.is_set() else 0


def _run(stack: Stack, endpoint: str, recorder: RunRecorder, faults: FaultLog,
         interrupted: Interrupt, grpc: int | None, foxglove: int | None = None,
         zenoh_config: str | None = None) -> None:
    """Start the services, wait for their tokens, then run the plant to its end (or Ctrl-C)."""
    commands = stack.commands
    with Bus(BusConfig(connect=[endpoint], zenoh_config=zenoh_config), "up") as bus:
        bus.subscribe(bus.keys.fault_all, Fault, faults.on_fault)
        bus.subscribe(bus.keys.truth, Truth, recorder.on_truth)
        bus.subscribe(bus.keys.controller_status, ControllerStatus, recorder.on_status)
        bus.subscribe(bus.keys.cmd_wheels, WheelCommand, recorder.on_command)
        services = [n for n in START_ORDER[1:-1] if n in commands]
        for service in services:
            stack.start(service)
        _wait_alive(bus, stack, set(services), interrupted)
        if grpc and not interrupted.is_set():
            print(f"live: rerun --connect rerun+http://127.0.0.1:{grpc}/proxy", flush=True)
        if foxglove and not interrupted.is_set():
            print(f"live: Foxglove, Open connection, ws://127.0.0.1:{foxglove}", flush=True)
        if not interrupted.is_set():
            stack.start("plant")
        while "plant" in stack.procs and stack.procs["plant"].poll() is None \
                and not interrupted.is_set():
            stack.check()
            time.sleep(0.1)
        stack.check()


# the logger's last line: "logger: <written> messages in <path> (received <n>, dropped <n>, ...,
# lost in holes <n>)"
_LOGGER_REPORT = re.compile(r"^logger: (\d+) messages in .* \(received \d+, dropped (\d+).*?"
                            r"(?:lost in holes (\d+))?\)$", re.M)


def _logger_report(log_tail: str) -> tuple[int, int, int] | None:
    """(messages written, dropped, lost on the way) from the logger's log, if it got that far."""
    found = _LOGGER_REPORT.findall(log_tail)
    return tuple(int(n or 0) for n in found[-1]) if found else None


def _wait_alive(bus: Bus, stack: Stack, services: set[str], interrupted: Interrupt,
                timeout_s: float = 60.0) -> None:
    alive: set[str] = set()
    bus.watch_alive(lambda service, up: (alive.add if up else alive.discard)(service))
    deadline = time.monotonic() + timeout_s
    while not services <= alive:
        stack.check()
        if interrupted.is_set():
            return
        if time.monotonic() > deadline:
            missing = ", ".join(sorted(services - alive))
            raise ServiceDied(missing, None, reason=f"held no liveliness token after {timeout_s:g} s")
        time.sleep(0.05)
