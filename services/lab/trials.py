"""The trials of a campaign and how they run: through the real services, in lockstep.

:func:`run_trial` starts the five services of one trial and stops them at its end;
:func:`run_lanes` keeps one set of services per job up across the trials (:class:`Lane`,
the run lifecycle of services.runs) and gives each trial the same result and log contents
(tests/test_lanes.py compares them). Shared by the paper's campaign (services.lab.campaign)
and the entrapment campaign (services.lab.entrapment: each trial on its own scenario).
"""

from __future__ import annotations

import random
import socket
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

import msgspec

from services.config import config_name
from services.rover import DEFAULT_ROVER
from services.up import Stack, ServiceDied, service_commands

__all__ = ["Trial", "trials", "rover_name", "run_trial", "free_endpoint", "Lane", "run_lanes"]


class Trial(msgspec.Struct, kw_only=True):
    """One run of the campaign."""

    rover_id: str
    mode: str
    v_ref: float
    trial: int
    seed: int
    log: str  # relative to the campaign directory
    wall_s: float = 0.0
    ok: bool = False
    error: str = ""


def trials(speeds, modes, n_trials: int, base_seed: int = 0) -> list[Trial]:
    """The trials of a campaign; trial k of every (speed, mode) shares seed base + k, so that
    modes are compared on the same soil and noise."""
    out = []
    for v_ref in speeds:
        for mode in modes:
            for k in range(n_trials):
                rover_id = f"{mode}-v{round(v_ref * 100):03d}-t{k}"
                out.append(Trial(rover_id=rover_id, mode=mode, v_ref=v_ref, trial=k,
                                 seed=base_seed + k, log=f"logs/{rover_id}.mcap"))
    return out


def rover_name(rover: str | Path) -> str:
    """How the manifest names a rover file (services.config.config_name)."""
    return config_name(rover)


def run_trial(trial: Trial, endpoint: str, scenario: str, out: Path, extra_plant: list[str],
              cancel: threading.Event | None = None, rover: str = DEFAULT_ROVER,
              distance_m: float | None = None) -> Trial:
    """Run one trial of ``rover`` (a rover file, given to the plant, sensors and controller)
    to its end (or until ``cancel`` is set); returns it with wall time and outcome.
    ``distance_m`` overrides the scenario's run length [m]; ``extra_plant``: further
    arguments of `rover plant`."""
    commands = service_commands(endpoint, scenario, "lockstep", trial.mode, trial.v_ref,
                                trial.seed, str(out / trial.log), rover_id=trial.rover_id,
                                rover=rover, distance_m=distance_m)
    commands["plant"] += extra_plant
    del commands["router"]
    wait = commands["plant"].index("--wait-for") + 1  # the prism track from the first truth on
    commands["plant"][wait] += ",groundtruth"
    log_dir = out / "services" / trial.rover_id
    log_dir.mkdir(parents=True, exist_ok=True)
    (out / trial.log).unlink(missing_ok=True)  # a re-run replaces the trial (the logger never overwrites)
    stack = Stack(commands, log_dir)
    start = time.monotonic()
    try:
        for name in ("logger", "sensors", "groundtruth", "controller", "plant"):
            stack.start(name)
        while stack.procs["plant"].poll() is None:
            if cancel is not None and cancel.is_set():
                trial.error = "cancelled"
                return trial
            stack.check()
            time.sleep(0.05)
        stack.check()
        trial.ok = True
    except ServiceDied as died:
        trial.error = str(died)
    finally:
        failures = stack.stop()  # a logger that did not stop cleanly may have lost its file end
        if trial.ok and failures:
            trial.ok, trial.error = False, "\n".join(str(f) for f in failures)
    trial.wall_s = time.monotonic() - start
    return trial


EPHEMERAL_PORTS = Path("/proc/sys/net/ipv4/ip_local_port_range")
LOWEST_FREE_PORT = 10_000  # chosen: above the well-known and most registered servers' ports


def free_port() -> int:
    """A free port of 127.0.0.1 below the kernel's ephemeral range: one bound and released
    inside that range can be taken by any outgoing connection before the server listens on
    it (a test's secured router once found its port in use)."""
    text = EPHEMERAL_PORTS.read_text() if EPHEMERAL_PORTS.exists() else "32768 60999"
    below = int(text.split()[0])
    for _ in range(200):
        port = random.randrange(LOWEST_FREE_PORT, below)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise OSError(f"no free port of 127.0.0.1 between {LOWEST_FREE_PORT} and {below}")


def free_endpoint() -> str:
    """A TCP endpoint on a free port of 127.0.0.1 (for a router)."""
    return f"tcp/127.0.0.1:{free_port()}"


class Lane:
    """The services of one lane of a campaign (logger, sensors, ground truth, controller,
    plant under rover id ``name``), up across its trials: each trial is a RunRequest
    (services.runs) instead of five process starts. :meth:`run` gives the same trial, and
    the same log contents, as :func:`run_trial` of fresh processes."""

    SERVICES = ("logger", "sensors", "groundtruth", "controller", "plant")
    START_TIMEOUT_S = 60.0  # every service holds its token within this [s]
    READY_TIMEOUT_S = 60.0  # a run's services are reset, or its file finished, within this [s]

    def __init__(self, name: str, endpoint: str, scenario: str, out: Path,
                 rover: str = DEFAULT_ROVER, extra_plant: Sequence[str] = ()):
        from schemas.messages import RunState
        from services.bus import Bus, BusConfig

        self.name = name
        self.log_dir = out / "services" / name
        self.log_dir.mkdir(parents=True, exist_ok=True)
        commands = service_commands(endpoint, scenario, "lockstep", "decel", None, 0, "", rover_id=name,
                                    rover=rover, serve=True)
        del commands["router"]
        wait = commands["plant"].index("--wait-for") + 1
        commands["plant"][wait] += ",groundtruth"
        commands["plant"] += list(extra_plant)
        self.stack = Stack(commands, self.log_dir)
        self._bus = Bus(BusConfig(connect=[endpoint], rover_id=name), "campaign")
        self._states: dict[tuple[str, str], RunState] = {}
        self._changed = threading.Condition()
        self._seq = 0
        self._bus.subscribe(self._bus.keys.run_state_all, RunState, self._on_state)
        self._requests = self._bus.publisher(self._bus.keys.run_request, reliable_block=True)

    def _on_state(self, state, key: str) -> None:
        with self._changed:
            self._states[(state.run, state.service)] = state
            self._changed.notify_all()

    def start(self) -> "Lane":
        """Start the services and wait for their tokens (ServiceDied if one fails)."""
        alive: set[str] = set()  # the tokens seen so far (one subscription: none is missed)
        self._bus.watch_alive(lambda service, up: (alive.add if up else alive.discard)(service))
        for name in self.SERVICES:
            self.stack.start(name)
        deadline = time.monotonic() + self.START_TIMEOUT_S
        while not set(self.SERVICES) <= alive:
            self.stack.check()
            if time.monotonic() > deadline:
                missing = ", ".join(sorted(set(self.SERVICES) - alive))
                raise ServiceDied(self.name, None, reason=f"{missing} not alive after {self.START_TIMEOUT_S:g} s")
            time.sleep(0.1)
        return self

    def _request(self, **fields) -> None:
        from schemas.messages import RunRequest

        with self._changed:
            for key in [k for k in self._states if k[0] == fields["run"]]:
                del self._states[key]  # a run's answers start afresh
        self._requests.put(RunRequest(stamp_ns=time.time_ns(), seq=self._seq, **fields))
        self._seq += 1

    def _wait(self, run: str, service: str, states: set[str], timeout_s: float,
              cancel: threading.Event | None):
        """The first answer of ``service`` for ``run`` in ``states`` (or a failure of any
        service for it); ServiceDied if a process exits or it takes ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._changed:
                failed = [s for (r, _), s in self._states.items() if r == run and s.state == "failed"]
                found = self._states.get((run, service))
                if failed or (found is not None and found.state in states):
                    return failed[0] if failed else found
                self._changed.wait(0.1)
            self.stack.check()
            if cancel is not None and cancel.is_set():
                return None
            if time.monotonic() > deadline:
                raise ServiceDied(service, None,
                                  reason=f"no answer to run {run or '(end)'} within {timeout_s:g} s")

    def run(self, trial: Trial, scenario: str, out: Path, cancel: threading.Event | None = None,
            distance_m: float | None = None) -> Trial:
        """Run ``trial`` of ``scenario`` (its log at ``out / trial.log``) to its end, then
        end the run (the log finished); returns it with wall time and outcome."""
        (out / trial.log).unlink(missing_ok=True)  # a re-run replaces the trial
        start = time.monotonic()
        try:
            self._request(run=trial.rover_id, scenario=scenario, seed=trial.seed, mode=trial.mode,
                          v_ref=trial.v_ref, distance_m=distance_m or 0.0, log=str(out / trial.log))
            end = self._wait(trial.rover_id, "plant", {"done"}, float("inf"), cancel)
            if end is None:  # cancelled: the lane is stopped (the logger finishes the file)
                trial.error = "cancelled"
                return trial
            self._request(run="", until_ns=end.last_ns)
            if end.state == "failed":
                trial.error = f"{end.service}: {end.detail}"
            finished = self._wait("", "logger", {"ready"}, self.READY_TIMEOUT_S, None)
            trial.ok = end.state == "done" and finished.state == "ready"
        except ServiceDied as died:
            trial.error = trial.error or str(died)
        finally:
            trial.wall_s = time.monotonic() - start
        return trial

    def close(self) -> list[ServiceDied]:
        """Stop the services; the failures of their stop (services.up.Stack.stop)."""
        self._bus.close()
        return self.stack.stop()


def run_lanes(todo: list[Trial], jobs: int, endpoint: str, scenario: str | Callable[[Trial], str],
              out: Path, rover: str, distance_m: float | None, cancel: threading.Event,
              on_done: Callable[[Trial], None], extra_plant: Sequence[str] = ()) -> None:
    """Run ``todo`` on ``jobs`` lanes (:class:`Lane`, ``lane<k>``), each taking the next
    trial when its last one ends; ``on_done(trial)`` (a lane's thread) for each trial run
    to its end (not for one the cancel stopped).
    ``scenario``: the scenario file of every trial, or a function giving each trial's.
    A lane whose services fail fails its trial and starts afresh for the next one. Returns
    when every trial has run, or at once (running trials stop) when ``cancel`` is set."""
    pending = list(reversed(todo))
    lock = threading.Lock()
    scenario_of = scenario if callable(scenario) else lambda trial: scenario

    def next_trial() -> Trial | None:
        with lock:
            return pending.pop() if pending and not cancel.is_set() else None

    def work(k: int) -> None:
        lane = None
        while (trial := next_trial()) is not None:
            try:
                if lane is None:  # assigned before it starts: a failed start is closed below
                    lane = Lane(f"lane{k}", endpoint, scenario_of(trial), out, rover, extra_plant)
                    lane.start()
                lane.run(trial, scenario_of(trial), out, cancel, distance_m)
            except ServiceDied as died:
                trial.error = str(died)
            if not trial.ok and lane is not None:  # a failed run may leave a service behind
                failures = lane.close()
                lane = None
                if failures and not trial.error:
                    trial.error = "\n".join(str(f) for f in failures)
            if trial.ok or not cancel.is_set():  # a trial stopped by the cancel is not done
                on_done(trial)
        if lane is not None:
            lane.close()

    # each lane says when it is done: Thread.join is not used to wait, because a Ctrl-C that
    # interrupts a join marks the still-running thread as stopped in CPython 3.11 (the
    # bpo-45274 handling in Thread._wait_for_tstate_lock), and the interpreter then exits
    # under a lane still closing its zenoh session (abort: "exception not rethrown")
    lanes_done = [threading.Event() for _ in range(min(jobs, len(todo)))]

    def lane_thread(k: int) -> None:
        try:
            work(k)
        finally:
            lanes_done[k].set()

    threads = [threading.Thread(target=lane_thread, args=(k,), name=f"lane{k}") for k in range(len(lanes_done))]
    for thread in threads:
        thread.start()
    try:
        for done in lanes_done:
            while not done.wait(0.2):  # in slices: a Ctrl-C reaches this thread at once
                pass
    except BaseException:  # Ctrl-C: the lanes stop their runs and their services
        cancel.set()
        for done in lanes_done:
            done.wait()
        raise
    for thread in threads:
        thread.join()
