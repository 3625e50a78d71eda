"""The bus: the only module of the stack that imports zenoh.

A :class:`Bus` is one Zenoh session of one service. It publishes msgspec messages as
MessagePack, decodes what it receives strictly (schema validation and finite numbers), and
turns every message it cannot use into a counted :class:`~schemas.messages.Fault` on
``rover/<id>/fault/<service>`` instead of an exception. It holds the service's liveliness
token and always closes its session (a zenoh session left open hangs the interpreter at exit).
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import threading
import time
from collections import defaultdict
from typing import Callable, Literal

import msgspec
import zenoh

from schemas.keys import Keys
from schemas.messages import Fault, rejection
from services.config import ConfigError, config_path
from services.peers import LEAVING_CODE, PEER_LOST_CODE, Peers

__all__ = [
    "BusConfig", "Bus", "Publisher", "add_bus_args", "bus_config_from_args",
    "BusError", "run_router", "wait_for_stop", "stop_on_signals", "DEFAULT_ROUTER",
    "MAX_MESSAGE_BYTES", "SIZE_CAP_SETTINGS", "size_cap_filter", "router_qos", "ground_view",
    "IDENTITY_METADATA", "TX_QUEUE",
]

# zenoh's own log, only when asked: RUST_LOG=zenoh_transport::common::pipeline=trace rover up
# shows every message a session drops, in the log of the process that dropped it
zenoh.try_init_log_from_env()

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
FAULT_REPORT_INTERVAL_S = 0.05  # at most one fault message per code per interval [s]
# Samples a polled subscription (Bus.subscribe_polled) holds before its session waits for
# the reader: chosen to cover about 10 ms at 100,000 msg/s, so a reader that takes them in
# batches never makes the session wait.
POLLED_CAPACITY = 4096
CLIENT_CONNECT_TIMEOUT_S = 10.0  # a client waits this long for its router at start-up [s]
# The largest message a session accepts [bytes]: the stack's largest is about 1 KB (a Truth
# of six wheels, a Fault with a long reason); one zenoh batch. Bigger ones are dropped on
# arrival (zenoh's low_pass_filter), so a flood of huge payloads cannot fill a queue, and
# are not even reassembled (transport/link/rx/max_message_size; shared memory is off, as on
# one host it carries large payloads past that limit).
MAX_MESSAGE_BYTES = 65_536
SIZE_CAP_SETTINGS = {"transport/link/rx/max_message_size": str(MAX_MESSAGE_BYTES),
                     "transport/shared_memory/enabled": "false"}


def size_cap_filter(limit: int = MAX_MESSAGE_BYTES) -> list[dict]:
    """The ``low_pass_filter`` section that drops every arriving put, delete, query or reply
    whose payload (and attachment) is over ``limit`` bytes, on every key."""
    return [{"id": "size_cap", "flows": ["ingress"], "messages": ["put", "delete", "query", "reply"],
             "key_exprs": ["**"], "size_limit": limit}]


def router_qos() -> list[dict]:
    """The ``qos/network`` section of every router of the stack: each put it forwards goes
    out with congestion control DROP, whatever its publisher asked for.

    A publisher's BLOCK (the lockstep keys) holds on its own link to the router; beyond the
    router a reader that is frozen, slow or out of reach (the radio link down, until the
    lease closes its session) fills only its own queue and loses its own messages: the
    router's thread that forwards the rover's loop never waits for it (zenoh holds a BLOCK
    message up to ``block/wait_before_close``, 5 s, for a full queue, and with it every
    message behind it from that publisher: the issue-22 stalls of 0.25 s to 11 s). A live
    reader keeps its queue from filling with :data:`TX_QUEUE`.
    """
    return [{"id": "never_block_the_rover", "messages": ["put", "delete"], "flows": ["egress"],
             "key_exprs": ["rover/**"], "overwrite": {"congestion_control": "drop"}}]


# Every session's transmit queue (``transport/link/tx/queue``; the router's toward each
# reader, each service's toward the router): 16 batches per data priority (zenoh's most; 2 by
# default) and a message of congestion control DROP waits up to 10 ms for a free one before it
# is dropped (1 ms by default). A service's queue: zenoh's default dropped state/wheels at the
# realtime plant itself, a put now and then (1-7 in a 10 m `rover up`, zenoh's pipeline trace:
# "dropped because it's over the deadline" in the plant alone, none at the router), whenever
# its transmit thread was not scheduled within 1 ms while its two batches were taken by the
# express truth. A router's queue toward a reader, measured here on 2 loaded cores (load 15),
# 1,400 msg/s through a router with DROP: the default queue lost 1.5 % (84 of 5,530) at a live
# reader on loopback, this one 0 of 4,382; beside a frozen reader (5 kB messages) the live
# reader's longest gap was 30 ms with this queue, 5.0 s with BLOCK (zenoh drops at once while
# a queue stays full, so the 10 ms are spent once per congestion, not per message).
TX_QUEUE = {"size": {"data_high": 16, "data": 16, "data_low": 16},
            "congestion_control": {"drop": {"wait_before_drop": 10_000}}}


def ground_view(interface: str, rate_hz: float, rover_id: str = "ex1") -> list[dict]:
    """The ``downsampling`` section of a rover-side recording: every key of the rover at most
    ``rate_hz`` out of network interface ``interface`` (the radio), faults and liveliness
    untouched; loopback (the loop, the rover's logger) keeps the full rate."""
    keys = Keys(rover_id)
    streams = [keys.imu, keys.ft_all, keys.truth, keys.state_wheels, keys.cmd_wheels,
               keys.controller_status, keys.groundtruth_prism]
    return [{"id": "ground_view", "interfaces": [interface], "messages": ["put"], "flows": ["egress"],
             "rules": [{"key_expr": key, "freq": rate_hz} for key in streams]}]


# The zenoh config's ``metadata/<this>``: the identity a session runs under (`rover keys init`
# writes it); its faults go on fault/<identity> (the only fault key the router lets it put).
IDENTITY_METADATA = "rover_identity"


class BusConfig(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """How a service joins the bus.

    mode: ``client`` (through a router), ``peer`` or ``router``; None keeps the mode of the
    Zenoh config file, else (no file, or a file without one) ``client``.
    connect / listen: Zenoh endpoints (loopback by default; other hosts for multi-host use).
    zenoh_config: a Zenoh JSON5 config file applied first (TLS, access control, ...).
    rover_id: the ``<id>`` of ``rover/<id>/...``.
    ground_view: (interface, Hz) for a router: downsample toward the ground (:func:`ground_view`).
    """

    mode: Literal["client", "peer", "router"] | None = None
    connect: list[str] | None = None
    listen: list[str] | None = None
    zenoh_config: str | None = None
    rover_id: str = "ex1"
    ground_view: tuple[str, float] | None = None

    def zenoh(self) -> zenoh.Config:
        """The Zenoh config: the file's settings, then mode, endpoints and no multicast.

        Without a file, a client connects to the local router, a router listens on it, and a
        peer listens where told; endpoints given here replace the file's. A client retries
        for ``CLIENT_CONNECT_TIMEOUT_S`` (unless the file sets its own timeout), so a router
        started at the same time is found. A file or endpoint zenoh refuses is a ConfigError
        naming it.
        """
        if self.zenoh_config:
            path = config_path(self.zenoh_config)  # a path, or a bundled name (zenoh/rover-router.json5)
            try:
                cfg = zenoh.Config.from_file(str(path))
            except zenoh.ZError as exc:
                raise ConfigError(f"{self.zenoh_config}: not a usable Zenoh config: {_reason(exc)}") from None
        else:
            cfg = zenoh.Config()
            cfg.insert_json5("scouting/multicast/enabled", "false")
            cfg.insert_json5("low_pass_filter", json.dumps(size_cap_filter()))
            for key, value in SIZE_CAP_SETTINGS.items():
                cfg.insert_json5(key, value)
        file_mode = json.loads(cfg.get_json("mode"))  # None: the file does not say
        mode = self.mode or file_mode or "client"
        cfg.insert_json5("mode", json.dumps(mode))
        if not self.zenoh_config:
            for name, value in TX_QUEUE.items():
                cfg.insert_json5(f"transport/link/tx/queue/{name}", json.dumps(value))
            if mode == "router":
                cfg.insert_json5("qos/network", json.dumps(router_qos()))
        if self.ground_view:
            cfg.insert_json5("downsampling", json.dumps(ground_view(*self.ground_view, self.rover_id)))
        connect = self.connect
        listen = self.listen
        if not self.zenoh_config:
            connect = connect if connect is not None else ([] if mode == "router" else [DEFAULT_ROUTER])
            listen = listen if listen is not None else ([DEFAULT_ROUTER] if mode == "router" else [])
        if mode == "client" and json.loads(cfg.get_json("connect/timeout_ms")) is None:
            cfg.insert_json5("connect/timeout_ms", str(round(CLIENT_CONNECT_TIMEOUT_S * 1000)))
            # reconnect to a restarted router within about a second (zenoh's default backs
            # off further: a loaded run here took 3.9 s to resume; 0.06-0.5 s with this)
            cfg.insert_json5("connect/retry", '{"period_init_ms": 250, "period_max_ms": 1000}')
        for name, endpoints in (("connect", connect), ("listen", listen)):
            if endpoints is None:
                continue
            try:
                cfg.insert_json5(f"{name}/endpoints", json.dumps(endpoints))
            except zenoh.ZError as exc:
                raise ConfigError(f"command line: --{name} {' '.join(endpoints)}: not a Zenoh "
                                  f"endpoint (like tcp/127.0.0.1:7447): {_reason(exc)}") from None
        return cfg


class BusError(RuntimeError):
    """The bus could not be joined (no router reachable, an endpoint in use, ...)."""


def _reason(exc: zenoh.ZError) -> str:
    """Zenoh's message without the Rust source locations it appends."""
    return re.sub(r" at \S+\.rs:\d+\.?", "", str(exc))


def add_bus_args(parser: argparse.ArgumentParser) -> None:
    """Add the options every service shares: how to reach the bus and which rover."""
    group = parser.add_argument_group("bus")
    group.add_argument("--rover-id", default="ex1", help="the <id> of rover/<id>/... (default ex1)")
    group.add_argument("--bus-mode", choices=["client", "peer"],
                       help="client (through the router; the default without a Zenoh config "
                       "file) or peer")
    group.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_ROUTER})")
    group.add_argument("--listen", action="append", metavar="ENDPOINT",
                       help="Zenoh endpoint to listen on (repeatable)")
    group.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file")


def bus_config_from_args(args: argparse.Namespace, mode: str | None = None) -> BusConfig:
    return BusConfig(
        mode=mode or args.bus_mode,
        connect=args.connect,
        listen=args.listen,
        zenoh_config=args.zenoh_config,
        rover_id=args.rover_id,
    )


class Publisher:
    """Publishes messages of one type on one key as MessagePack."""

    def __init__(self, publisher: zenoh.Publisher):
        self._publisher = publisher
        self._encoder = msgspec.msgpack.Encoder()

    def put(self, message: msgspec.Struct) -> None:
        self._publisher.put(self._encoder.encode(message))

    def put_raw(self, payload: bytes) -> None:
        """Publish bytes as they are (for replaying logs and for testing bad input)."""
        self._publisher.put(payload)


class Bus:
    """One service's session on the bus. Use it as a context manager."""

    def __init__(self, config: BusConfig, service: str):
        self.config = config
        self.service = service
        self.keys = Keys(config.rover_id)
        self.rejected: dict[str, int] = defaultdict(int)  # by reason code
        self._faults_sent: dict[str, float] = {}  # code -> when last published (monotonic)
        self._faults_held: dict[str, Fault] = {}  # code -> newest report inside its interval
        self._fault_timers: dict[str, threading.Timer] = {}  # code -> the send of its held report
        self._closed = False
        self._lock = threading.Lock()
        self._closables: list = []
        self._token = None  # this service's liveliness token, once declared
        zenoh_config = config.zenoh()
        try:
            self._session = zenoh.open(zenoh_config)
        except zenoh.ZError as exc:
            where = "listen" if config.mode == "router" else "connect"
            endpoints = zenoh_config.get_json(f"{where}/endpoints")
            hint = ("; is a router running there? start one with `rover router` (or give its "
                    "endpoint with --connect)") if where == "connect" else ""
            if where == "connect" and "tls/" in str(endpoints):  # a refused handshake looks the same
                hint = ("; is the router running there, and were this --zenoh-config's certificates "
                        "made by the same `rover keys init` as the router's (its CA)? docs/security.md")
            raise BusError(f"cannot join the bus ({where} {endpoints}): {_reason(exc)}{hint}") from None
        metadata = json.loads(zenoh_config.get_json("metadata")) or {}
        self.identity = metadata.get(IDENTITY_METADATA) if isinstance(metadata, dict) else None
        # faults go out in the name of the identity (fault/ground for the ground's logger),
        # the service's own name without one
        # BLOCK: a fault (or a goodbye) is rare and never dropped at its source
        self._fault_pub = Publisher(self._session.declare_publisher(
            self.keys.fault(self.identity or service), congestion_control=zenoh.CongestionControl.BLOCK))
        self._fault_seq = 0

    # -- lifecycle -----------------------------------------------------------------------
    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # a service that stops says goodbye; one that dies of an error vanishes (peer_lost)
        self.close(leaving=exc_type is None or issubclass(exc_type, (KeyboardInterrupt, SystemExit)))

    def close(self, leaving: bool = True) -> None:
        """Say goodbye (``leaving``, services.peers), undeclare everything and close the
        session (idempotent)."""
        if self._session is None:
            return
        token = self._token
        for entity in reversed(self._closables):  # no more samples, so no more faults from them
            if entity is not token:
                try:
                    entity.undeclare()
                except zenoh.ZError:
                    pass
        self._closables = [token] if token is not None else []
        if leaving:  # after its own subscriptions went: a service does not hear its own goodbye
            self._goodbye()
        if token is not None:
            try:
                token.undeclare()
            except zenoh.ZError:
                pass
        self._closables.clear()
        self._token = None
        with self._lock:  # held faults go out before the session closes; later ones are dropped
            self._closed = True
            for timer in self._fault_timers.values():
                timer.cancel()
            self._fault_timers.clear()
            held, self._faults_held = list(self._faults_held.values()), {}
            for fault in held:
                self._send(fault, time.monotonic())
        self._session.close()
        self._session = None

    # -- publishing ----------------------------------------------------------------------
    def publisher(self, key: str, reliable_block: bool = False, express: bool = True) -> Publisher:
        """A publisher on ``key``; ``reliable_block`` makes it wait rather than drop when
        the network is congested (for the lockstep keys); ``express`` sends each message at
        once (lowest latency) instead of batching (a put then costs about 1 us, not 15)."""
        congestion = zenoh.CongestionControl.BLOCK if reliable_block else zenoh.CongestionControl.DROP
        pub = self._session.declare_publisher(key, congestion_control=congestion, express=express)
        self._closables.append(pub)
        return Publisher(pub)

    @property
    def token_key(self) -> str:
        """This session's liveliness token: ``rover/<id>/alive/<identity>``, or
        ``alive/<service>`` without an identity (the only token the router lets it hold)."""
        return self.keys.alive(self.identity or self.service)

    def alive(self, up: bool = True) -> None:
        """Declare this service's liveliness token (:attr:`token_key`); with ``up`` False,
        say goodbye and undeclare it (the service's work is done: the simulated plant at the
        end of its run, so that the controller expects its IMU stream to end)."""
        if up:
            self._token = self._session.liveliness().declare_token(self.token_key)
            self._closables.append(self._token)
        elif self._token is not None:
            self._goodbye()
            self._closables.remove(self._token)
            self._token.undeclare()
            self._token = None

    def _goodbye(self) -> None:
        """Before the token goes on purpose: a ``leaving`` event naming it, so that the
        router's watch (services.peers) knows it for no fault."""
        if self._token is not None:
            self.fault(LEAVING_CODE, f"{self.service} stops: its token goes on purpose", self.token_key,
                       count=0, active=False, force=True)

    def fault(self, code: str, reason: str, key: str = "", count: int = 1,
              active: bool = True, stamp_ns: int | None = None, force: bool = False) -> None:
        """Report a fault, at most one per code per interval unless ``force``: a report
        inside the interval is held, and the newest held one (with its count) goes out when
        the interval ends, so the last reason and count always reach the bus."""
        fault = Fault(stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns, seq=0,
                      service=self.service, code=code, reason=reason, key=key, count=count,
                      active=active)
        now = time.monotonic()
        with self._lock:
            if self._closed:
                return  # the session is gone: nowhere to report
            last = self._faults_sent.get(code)
            if not force and active and last is not None and now - last < FAULT_REPORT_INTERVAL_S:
                if code not in self._fault_timers:
                    timer = threading.Timer(FAULT_REPORT_INTERVAL_S - (now - last),
                                            self._send_held, (code,))
                    timer.daemon = True
                    self._fault_timers[code] = timer
                    timer.start()
                self._faults_held[code] = fault
                return
            self._faults_held.pop(code, None)  # superseded by this report
            timer = self._fault_timers.pop(code, None)
            if timer is not None:
                timer.cancel()
            self._send(fault, now)

    def _send_held(self, code: str) -> None:
        with self._lock:
            self._fault_timers.pop(code, None)
            fault = self._faults_held.pop(code, None)
            if fault is not None and not self._closed:
                self._send(fault, time.monotonic())

    def _send(self, fault: Fault, now: float) -> None:
        """Publish a fault with the next seq (the caller holds the lock)."""
        self._faults_sent[fault.code] = now
        self._fault_pub.put(msgspec.structs.replace(fault, seq=self._fault_seq))
        self._fault_seq += 1

    # -- subscribing ---------------------------------------------------------------------
    def subscribe(self, key: str, type_: type, handler: Callable[[object, str], None]) -> None:
        """Call ``handler(message, key)`` for every valid message of ``type_`` on ``key``.

        A payload that does not decode, breaks the schema or holds a non-finite number is
        counted in ``rejected``, reported as a fault naming the reason, and dropped. An
        exception in the handler is reported the same way; it never reaches zenoh.
        """
        decoder = msgspec.msgpack.Decoder(type_)
        exact = "*" not in key and "$" not in key  # every sample has this key: no per-sample str

        def on_sample(sample: zenoh.Sample) -> None:
            sample_key = key if exact else str(sample.key_expr)
            try:
                message = decoder.decode(sample.payload.to_bytes())
            except msgspec.DecodeError as exc:
                self.reject(*rejection(exc, type_.__name__), sample_key)
                return
            try:
                handler(message, sample_key)
            except Exception as exc:  # a bug in a handler must not kill the subscriber
                self.reject("handler", f"{type(exc).__name__}: {exc}", sample_key)

        self._closables.append(self._session.declare_subscriber(key, on_sample))

    def subscribe_raw(self, key: str, handler: Callable[[bytes, str], None]) -> None:
        """Call ``handler(payload, key)`` with the raw bytes of every sample on ``key``."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                handler(sample.payload.to_bytes(), str(sample.key_expr))
            except Exception as exc:
                self.reject("handler", f"{type(exc).__name__}: {exc}", str(sample.key_expr))

        self._closables.append(self._session.declare_subscriber(key, on_sample))

    def subscribe_polled(self, key: str, capacity: int = POLLED_CAPACITY) -> Callable[[int], list[tuple[bytes, str]]]:
        """A subscription read by the caller's own thread: ``take(n)`` returns at once the
        first ``n`` (at most) samples waiting, as ``(payload, key)``, oldest first ([] when
        none). No callback thread: samples wait in zenoh's FIFO of ``capacity`` samples, and
        a full FIFO holds the session's receiving (back-pressure) until ``take`` is called.
        Call ``take`` only before the bus is closed."""
        sub = self._session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        self._closables.append(sub)
        try_recv = sub.try_recv

        def take(n: int) -> list[tuple[bytes, str]]:
            out = []
            for _ in range(n):
                sample = try_recv()
                if sample is None:
                    break
                out.append((sample.payload.to_bytes(), str(sample.key_expr)))
            return out

        return take

    def reject(self, code: str, reason: str, key: str = "") -> None:
        """Count a rejected input and report it on the fault key."""
        with self._lock:
            self.rejected[code] += 1
            count = self.rejected[code]
        self.fault(code, reason, key, count=count)

    def watch_alive(self, handler: Callable[[str, bool], None], pattern: str | None = None) -> None:
        """Call ``handler(service, alive)`` as liveliness tokens appear and vanish."""

        def on_sample(sample: zenoh.Sample) -> None:
            service = str(sample.key_expr).rsplit("/", 1)[-1]
            handler(service, sample.kind == zenoh.SampleKind.PUT)

        sub = self._session.liveliness().declare_subscriber(
            pattern or self.keys.alive_all, on_sample, history=True)
        self._closables.append(sub)

    def wait_alive(self, services: set[str], timeout_s: float = 15.0,
                   pattern: str | None = None) -> bool:
        """Block until every named service holds its liveliness token; False on timeout."""
        seen: set[str] = set()
        ready = threading.Event()

        def on_alive(service: str, alive: bool) -> None:
            (seen.add if alive else seen.discard)(service)
            if services <= seen:
                ready.set()

        self.watch_alive(on_alive, pattern)
        ok = ready.wait(timeout_s)
        time.sleep(0.05)  # the services' subscriptions were declared before their tokens
        return ok


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (call from the main thread)."""
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda signum, frame: stop.set())
    signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    return stop


def wait_for_stop(stop: threading.Event | None = None, poll_s: float = 0.2) -> threading.Event:
    """Block until SIGINT or SIGTERM; returns the event."""
    stop = stop or stop_on_signals()
    while not stop.is_set():
        stop.wait(poll_s)
    return stop


PEER_CHECK_S = 0.1  # how often the router judges the tokens that went (services.peers) [s]


def run_router(listen: list[str], zenoh_config: str | None = None,
               stop: threading.Event | None = None,
               ground_view: tuple[str, float] | None = None, rover_id: str = "ex1") -> None:
    """Run a Zenoh router in this process until SIGINT/SIGTERM; ``ground_view``:
    (interface, Hz) downsamples the rover's streams toward the ground.

    It holds ``rover/<rover_id>/alive/router`` (the logger's sign that its link is up) and
    watches the rover's tokens: one that goes without a goodbye is a ``peer_lost`` fault on
    ``fault/router`` naming it (``key`` its token), cleared once every lost peer is back
    (services.peers)."""
    config = BusConfig(mode="router", listen=listen or None, zenoh_config=zenoh_config,
                       ground_view=ground_view, rover_id=rover_id)
    stop = stop or stop_on_signals()
    peers = Peers()
    with Bus(config, "router") as bus:
        bus.watch_alive(lambda name, up: peers.token(name, up, time.monotonic()))
        bus.subscribe(bus.keys.fault_all, Fault, lambda fault, key: fault.code == LEAVING_CODE
                      and peers.leaving(fault.key.rsplit("/", 1)[-1], time.monotonic()))
        bus.alive()
        endpoints = json.loads(config.zenoh().get_json("listen/endpoints"))  # flags or file
        if isinstance(endpoints, dict):  # a file's per-mode form, or zenoh's default
            endpoints = endpoints.get("router", [])
        print(f"router listening on {', '.join(endpoints) or 'zenoh defaults'} for rover {rover_id}"
              + (f"; the ground view out of {ground_view[0]} at {ground_view[1]:g} Hz" if ground_view else ""),
              flush=True)
        while not stop.wait(PEER_CHECK_S):
            for report in peers.tick(time.monotonic()):
                bus.fault(PEER_LOST_CODE, report.reason, bus.keys.alive(report.name), count=report.count,
                          active=report.active, force=True)
