"""`rover controller` as a real process over Zenoh on loopback."""

from __future__ import annotations

import math
import os
import time

import msgspec
import pytest

from schemas.messages import STOP, ControllerStatus, Fault, Imu, Vec3, WheelCommand, Wrench
import services.bus as bus_module
from services.bus import Bus, BusConfig, BusError
from services.config import override
from services.controller.core import Rejected, WatchedController, load_controller_config
from services.rover import load_rover
from tests.conftest import free_port, wait_alive, wait_until

YAW_RATE = -0.2  # a steady drift to the right [rad/s]
DT_NS = 5_000_000  # 200 Hz IMU clock


def imu(i: int, yaw_rate: float = YAW_RATE, stamp_ns: int | None = None) -> Imu:
    return Imu(stamp_ns=i * DT_NS if stamp_ns is None else stamp_ns, seq=i,
               gyro=Vec3(0.0, 0.0, yaw_rate), accel=Vec3(0.0, 0.0, 9.81), mag=Vec3(2e-5, 0.0, -4e-5))


class FakeClock:
    """Wall time the test sets [s]."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def watched(rover: str = "rovers/ex1.toml", timeout_s: float = 0.1):
    clock = FakeClock()
    config = override(load_controller_config(), imu_timeout_s=timeout_s)
    return WatchedController(config, load_rover(rover), clock), clock


def test_the_imu_watchdog_stops_every_wheel_on_the_injected_clock():
    ctl, clock = watched("rovers/six-wheel.toml")
    assert ctl.poll() == (None, None)  # not armed before the first sample
    clock.now += 10.0
    assert ctl.poll() == (None, None)
    for i in range(8):
        output, fault = ctl.on_imu(imu(i))
        assert fault is None and (output is not None) == (i % 4 == 0)  # 50 Hz of a 200 Hz clock
        clock.now += 0.005
    clock.now += 0.09  # 95 ms since the last sample: within the 0.1 s timeout
    assert ctl.poll() == (None, None) and not ctl.stale
    clock.now += 0.01  # 105 ms
    (command, status), fault = ctl.poll()  # past it: trips once ...
    assert fault is True and ctl.stale
    assert command.mode == status.mode == STOP and command.v == [0.0] * 6
    assert status.fault == "imu_stale"
    clock.now += 0.02
    (again, _), fault = ctl.poll()  # ... and keeps commanding zero while stale, without a new fault
    assert fault is None and again.v == [0.0] * 6 and again.tick == command.tick + 1
    output, fault = ctl.on_imu(imu(8))  # samples return: the fault clears, driving resumes
    assert fault is False and not ctl.stale
    assert output is not None and output[0].mode == "decel" and len(output[0].v) == 6
    assert ctl.poll() == (None, None)


def test_the_watchdog_is_polled_when_it_would_trip_not_on_every_period():
    """The shell sleeps until the poll has something to do: the trip moment while samples
    flow (so a 100 ms timeout trips 1 ms late, never early), a control period while stale."""
    ctl, clock = watched(timeout_s=0.1)
    assert ctl.next_poll_s(0.02) == pytest.approx(0.1)  # not armed: nothing can trip
    ctl.on_imu(imu(0))
    clock.now += 0.03
    due = ctl.next_poll_s(0.02)
    assert due == pytest.approx(0.07 + 0.001)
    clock.now += due - 0.002
    assert ctl.poll() == (None, None) and not ctl.stale  # just before: nothing
    clock.now += 0.002
    (command, _), fault = ctl.poll()  # at the due time: it trips
    assert fault is True and command.mode == STOP
    assert ctl.next_poll_s(0.02) == 0.02  # stale: a stop command every control period


def test_a_frozen_or_refused_sample_does_not_feed_the_watchdog():
    ctl, clock = watched()
    ctl.on_imu(imu(0))
    for _ in range(30):  # the IMU clock stuck at one stamp, still sending
        clock.now += 0.005
        assert ctl.on_imu(imu(0)) == (None, None)
    with pytest.raises(Rejected):
        ctl.on_imu(imu(1, yaw_rate=1e300))
    (command, _), fault = ctl.poll()
    assert fault is True and command.mode == STOP


def test_at_the_end_of_a_run_the_watchdog_stands_down_until_the_next_run():
    ctl, clock = watched()
    for i in range(4):
        ctl.on_imu(imu(i))
    ctl.stand_down()  # the plant's token went away: the IMU stream ends by design
    ctl.on_imu(imu(4))  # a sample still in flight does not re-arm it
    clock.now += 10.0
    assert ctl.poll() == (None, None) and not ctl.stale
    ctl.stand_down(False)  # a new run: unarmed until its first sample ...
    clock.now += 10.0
    assert ctl.poll() == (None, None)
    ctl.on_imu(imu(5))  # ... then a real loss of the IMU is a fault again
    clock.now += 0.2
    (command, _), fault = ctl.poll()
    assert fault is True and command.mode == STOP


def test_the_controller_stands_down_when_the_plant_ends_its_run_not_while_it_runs(procs, router, bus):
    """Over the bus: with the simulated plant's token held, a lost IMU stream is imu_stale;
    once the plant drops its token (its run is over), the stream's end is no fault."""
    proc = procs.start("controller", "--connect", router, "--imu-timeout-s", "0.1")
    faults = []
    bus.subscribe(bus.keys.fault("controller"), Fault, lambda m, k: faults.append(m))
    wait_alive(bus, {"controller"})
    pub = bus.publisher(bus.keys.imu, reliable_block=True)
    with Bus(BusConfig(connect=[router]), "plant") as plant:
        plant.alive()
        assert wait_until(lambda: "plant's run started" in procs.output(proc))
        for i in range(40):
            pub.put(imu(i))
        assert wait_until(lambda: any(f.code == "imu_stale" and f.active for f in faults))  # a real loss
        pub.put(imu(40))
        assert wait_until(lambda: any(f.code == "imu_stale" and not f.active for f in faults))
        for i in range(41, 80):
            pub.put(imu(i))
        plant.alive(False)  # as `rover plant` does at the end of its run
        assert wait_until(lambda: "standing down" in procs.output(proc))
    count = len(faults)
    time.sleep(0.5)  # five timeouts without a sample
    assert len(faults) == count, faults[count:]


@pytest.fixture
def controller(procs, router, bus):
    procs.start("controller", "--connect", router, "--imu-timeout-s", "0.1")
    received = {"cmd": [], "status": [], "fault": []}
    bus.subscribe(bus.keys.cmd_wheels, WheelCommand, lambda m, k: received["cmd"].append((time.monotonic(), m)))
    bus.subscribe(bus.keys.controller_status, ControllerStatus, lambda m, k: received["status"].append(m))
    bus.subscribe(bus.keys.fault("controller"), Fault, lambda m, k: received["fault"].append((time.monotonic(), m)))
    wait_alive(bus, {"controller"})
    return received


def test_drift_right_slows_left_at_50_hz_then_stops_when_the_stream_stops(bus, controller):
    pub = bus.publisher(bus.keys.imu, reliable_block=True)
    n = 400  # 2 s of IMU clock
    for i in range(n):
        pub.put(imu(i))
        time.sleep(0.0005)
    last_sent = time.monotonic()
    assert wait_until(lambda: any(m.mode == "stop" for _, m in controller["cmd"]), timeout=2.0)
    driving = [m for _, m in controller["cmd"] if m.mode == "decel"]
    assert [m.imu_stamp_ns for m in driving] == [k * 20_000_000 for k in range(n // 4)]
    for m in driving:  # EX1's wheels: fl, fr, rl, rr
        fl, fr, rl, rr = m.v
        assert fr == rr == 0.5  # the right side is never touched
        assert fl == rl <= 0.5 and fl >= 0.2
    assert driving[-1].v[0] < 0.5  # the drift has been corrected on the left
    statuses = {s.imu_stamp_ns: s for s in controller["status"] if s.mode == "decel"}
    for stamp, status in statuses.items():
        assert status.psi == pytest.approx(YAW_RATE * stamp * 1e-9, abs=1e-9)
        assert status.u == pytest.approx(3.0 * status.theta_prime)
    stop_time, stop = next((t, m) for t, m in controller["cmd"] if m.mode == "stop")
    assert stop.v == [0.0, 0.0, 0.0, 0.0]
    # not before the timeout; when after it is the watchdog's poll on the injected clock
    # (test_the_watchdog_* above): over the bus it is the scheduler's on a loaded machine
    assert stop_time - last_sent >= 0.1
    # the fault goes out beside the stop command, not before it: waited for, not assumed
    assert wait_until(lambda: any(f.code == "imu_stale" for _, f in controller["fault"]))
    assert next(f for _, f in controller["fault"] if f.code == "imu_stale").active
    pub.put(imu(n))  # samples return: the fault clears and driving resumes
    pub.put(imu(n + 4))
    assert wait_until(lambda: any(not f.active for _, f in controller["fault"] if f.code == "imu_stale"))
    assert wait_until(lambda: controller["cmd"][-1][1].mode == "decel")


def test_bad_input_is_rejected_with_a_reason_and_the_next_good_sample_served(bus, controller):
    pub = bus.publisher(bus.keys.imu, reliable_block=True)
    enc = msgspec.msgpack.Encoder()
    for i in range(8):
        pub.put(imu(i))
    bad = [
        ("decode", os.urandom(64)),
        ("decode", enc.encode(Wrench(stamp_ns=0, seq=0, wheel="fl", fx=1, fy=0, fz=0, tx=0, ty=0, tz=0))),
        ("nonfinite", enc.encode(imu(8, yaw_rate=float("nan")))),
        ("nonfinite", enc.encode(imu(8, yaw_rate=float("inf")))),
        ("out_of_range", enc.encode(imu(8, yaw_rate=1e300))),
        ("stamp_backwards", enc.encode(imu(1))),
    ]
    for i, (_, payload) in enumerate(bad):
        pub.put_raw(payload)
        time.sleep(0.06)  # faults of one code are rate-limited to one per 50 ms
        pub.put(imu(8 + i))  # the good stream goes on between bad samples
    pub.put(imu(20))
    assert wait_until(lambda: any(m.imu_stamp_ns == 20 * DT_NS for _, m in controller["cmd"]))
    faults = [f for _, f in controller["fault"]]
    codes = [f.code for f in faults]
    for code in {c for c, _ in bad}:
        assert code in codes
    assert codes.count("decode") == 2 and codes.count("nonfinite") == 2
    wrong_schema = [f for f in faults if f.code == "decode"][1]
    assert wrong_schema.reason == "Imu: Object contains unknown field `wheel`"
    assert any("$.gyro.z" in f.reason for f in faults if f.code == "nonfinite")
    assert max(f.count for f in faults if f.code == "decode") == 2  # counted, not just reported
    ticks = [m.imu_stamp_ns for _, m in controller["cmd"] if m.mode == "decel"]
    assert ticks == sorted(ticks) and ticks[-1] == 20 * DT_NS
    status = controller["status"][-1]
    assert status.rejected == 2 and status.samples == 15  # 8 + 6 + 1 good; out of range and backwards refused by the core


def test_a_burst_of_bad_input_is_reported_with_its_full_count(bus, controller):
    """Reports of one code are rate-limited, but the newest one, with the running count,
    goes out when the interval ends: no count stays behind in the service."""
    pub = bus.publisher(bus.keys.imu, reliable_block=True)
    for _ in range(10):
        pub.put_raw(os.urandom(64))
    assert wait_until(lambda: any(f.code == "decode" and f.count == 10 for _, f in controller["fault"]),
                      timeout=2.0)
    assert len([f for _, f in controller["fault"] if f.code == "decode"]) <= 3  # rate-limited


def test_a_frozen_imu_clock_does_not_keep_the_wheels_driving(bus, controller):
    """Samples repeating one stamp carry no new information: the watchdog stops the wheels."""
    pub = bus.publisher(bus.keys.imu, reliable_block=True)
    for i in range(8):
        pub.put(imu(i))
    assert wait_until(lambda: any(m.mode == "decel" for _, m in controller["cmd"]))
    frozen_since = time.monotonic()
    while time.monotonic() - frozen_since < 0.4:  # the IMU clock stuck at sample 7, still sending
        pub.put(imu(7))
        time.sleep(0.005)
    stops = [t for t, m in controller["cmd"] if m.mode == "stop"]
    assert stops and stops[0] - frozen_since <= 0.2  # the 0.1 s timeout plus a period and latency
    assert any(f.code == "imu_stale" and f.active for _, f in controller["fault"])


def test_a_service_started_before_its_router_joins_when_it_comes(procs):
    """Started together (as docker compose does), a client waits for its router."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs.start("controller", "--connect", endpoint)
    time.sleep(1.5)  # no router yet
    procs.start("router", "--listen", endpoint)
    with Bus(BusConfig(connect=[endpoint]), "test") as bus:
        wait_alive(bus, {"controller"}, timeout=15)


def test_no_router_is_one_clear_error(monkeypatch):
    monkeypatch.setattr(bus_module, "CLIENT_CONNECT_TIMEOUT_S", 0.2)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(BusError, match=f"cannot join the bus.*{endpoint}.*start one with `rover router`"):
        Bus(BusConfig(connect=[endpoint]), "test")


def test_a_six_wheel_rover_file_gives_six_wheel_commands(procs, router, bus):
    procs.start("controller", "--connect", router, "--rover", "configs/rovers/six-wheel.toml")
    commands = []
    bus.subscribe(bus.keys.cmd_wheels, WheelCommand, lambda m, k: commands.append(m))
    wait_alive(bus, {"controller"})
    pub = bus.publisher(bus.keys.imu, reliable_block=True)
    for i in range(101):  # 0.5 s of a drift to the right: psi -0.1 rad, past the deadband
        pub.put(imu(i))
    assert wait_until(lambda: commands and commands[-1].imu_stamp_ns == 100 * DT_NS)
    left, right = commands[-1].v[0::2], commands[-1].v[1::2]  # fl fr ml mr rl rr
    assert len(commands[-1].v) == 6 and right == [0.5] * 3 and left == [left[0]] * 3 < right


def test_a_v_ref_above_the_rovers_top_speed_is_one_line_naming_both(procs):
    proc = procs.start("controller", "--v-ref", "1.2", "--mode", "kinematic",
                       "--rover", "rovers/six-wheel.toml", "--connect", "tcp/127.0.0.1:1")
    assert proc.wait(30) == 2
    out = procs.output(proc)
    assert out.strip() == ("rover controller: command line v_ref 1.2 above rovers/six-wheel.toml "
                           "body.top_speed 1.0")


def test_with_a_path_it_follows_the_pose_source_the_prism_track_too(procs, router, bus):
    """--scenario with a path: psi_ref comes from the guidance on the pose stream (here the
    total station's PrismPosition, --pose prism); a tick waits for the pose it needs."""
    from schemas.messages import PrismPosition

    procs.start("controller", "--connect", router, "--scenario", "scenarios/cross-slope.toml",
                "--pose", "prism")
    statuses = []
    bus.subscribe(bus.keys.controller_status, ControllerStatus, lambda m, k: statuses.append(m))
    wait_alive(bus, {"controller"})
    prism = bus.publisher(bus.keys.groundtruth_prism, reliable_block=True)
    pub = bus.publisher(bus.keys.imu, reliable_block=True)
    for i in range(101):  # driving along X, 0.5 m left of the path Y = 0; no yaw
        prism.put(PrismPosition(stamp_ns=i * DT_NS, seq=i, clock="sim",
                                position=Vec3(0.0025 * i, 0.5, 0.0), east=0.0, north=0.0,
                                height=0.0, lock="locked", rc=0, sigma=0.001, latency_ns=0,
                                instrument_ms=0))
        pub.put(imu(i, yaw_rate=0.0))
    assert wait_until(lambda: statuses and statuses[-1].imu_stamp_ns == 100 * DT_NS)
    late = statuses[-1]
    lookahead = 1.5  # configs/controller.toml [guidance]
    assert late.psi_ref == pytest.approx(math.atan2(-0.5, lookahead), abs=1e-9)  # turn right
    assert late.theta > 0.04 and late.v_right < 0.5 == late.v_left  # decel slows the right
    assert statuses[0].psi_ref == pytest.approx(0.0)  # before any pose: the scenario's start
