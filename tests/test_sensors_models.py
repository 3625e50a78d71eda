"""The sensor cores: statistics of the error models, rates and stamps, frames, seeds, config,
the rover's wheels (one F/T sensor per wheel of the rover file), EX1's noise unchanged."""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
import time

import msgspec
import numpy as np
import pytest

from schemas.keys import Keys
from schemas.messages import Pose, Truth, Twist, WheelTruth
from services.config import ConfigError, config_path, from_dict, load_config
from services.rover import load_rover
from services.sensors import node
from services.sensors.config import IDENTITY, SensorsConfig, TriadConfig, check_imu_rate, ft_mount, triad
from services.sensors.models import ChannelModel, ImuModel, RateSchedule, wheel_force
from services.sensors.sim import BadTruth, SimSensors

G = 9.80665
EX1 = load_rover("rovers/ex1.toml")
SIX = load_rover("rovers/six-wheel.toml")
WHEELS = EX1.names
SIDE = {w.name: w.side for r in (EX1, SIX) for w in r.wheels}


# The model's tests run its F/T channels as an ATI Mini40 SI-80-4 (the sensor shipped before
# issue 24; these figures are in the tests below): the model is the same for any calibration,
# the shipped one (configs/sensors.toml, a Mini45 SI-290-10) only changes the numbers.
MINI40 = {"ft.force.range": [80.0, 80.0, 240.0], "ft.force.resolution": [0.02, 0.02, 0.04],
          "ft.force.noise_rms": [0.02, 0.02, 0.04], "ft.torque.range": 4.0,
          "ft.torque.resolution": 5.0e-4, "ft.torque.noise_rms": 5.0e-4,
          "ft.offset_sigma": [1.6, 1.6, 4.8, 0.08, 0.08, 0.08]}


def config(**changes) -> SensorsConfig:
    """The shipped config as a Mini40 (MINI40) with nested changes, e.g.
    config(**{"imu.gyro.bias": 0.01})."""
    data = msgspec.to_builtins(load_config("sensors.toml", SensorsConfig))
    for path, value in {**MINI40, **changes}.items():
        *parents, leaf = path.split(".")
        target = data
        for name in parents:
            target = target[name]
        target[leaf] = value
    return from_dict(data, SensorsConfig, "test")


QUIET = {f"imu.{s}.{f}": 0.0 for s in ("gyro", "accel", "mag")
         for f in ("resolution", "noise_density", "noise_rms", "bias_sigma", "bias_rw")}
QUIET.update({f"ft.{s}.{f}": 0.0 for s in ("force", "torque")
              for f in ("resolution", "noise_rms", "bias_sigma")})
# An F/T sensor whose axes are the body axes, without cross-talk (its offset and the assembly's
# weight as shipped: the tare takes them out), and one as before the mount, cross-talk,
# offset and weight were modelled (the same samples as the code of that time).
PLAIN = {"ft.mount": IDENTITY, "ft.crosstalk": [0.0] * 6}
BEFORE = {**PLAIN, "ft.offset_sigma": [0.0] * 6, "ft.assembly_mass_kg": 0.0}


def quiet_triad(**fields) -> TriadConfig:
    """A triad without any error term but those given (every field is required)."""
    zero = dict(resolution=0.0, noise_density=0.0, noise_rms=0.0, bias=0.0, bias_sigma=0.0,
                bias_rw=0.0, scale_error=0.0)
    return TriadConfig(**{**zero, **fields})


def wheel(fx=5.0, fy=0.5, fz=59.0, torque=1.2, omega=5.0) -> WheelTruth:
    return WheelTruth(slip=0.1, slip_angle=0.0, sinkage=0.01, fx=fx, fy=fy, fz=fz, torque=torque,
                      omega=omega, entrapped=False)


def truth(stamp_ns=0, yaw=0.0, yaw_rate=0.0, ax=0.0, ay=0.0, wheels=None) -> Truth:
    return Truth(stamp_ns=stamp_ns, seq=0, pose=Pose(x=0.0, y=0.0, yaw=yaw),
                 twist=Twist(vx=0.0, vy=0.0, yaw_rate=yaw_rate, ax=ax, ay=ay),
                 wheels=wheels or [wheel() for _ in WHEELS], stuck=False, done=False)


def run(sensors: SimSensors, n: int, period_ns=5_000_000, start_ns=0, **kw):
    """Feed n truths at the period; the IMU samples and Wrench lists produced."""
    imus, wrenches = [], []
    for k in range(n):
        imu, ws = sensors.step(truth(start_ns + k * period_ns, **kw))
        if imu is not None:
            imus.append(imu)
        if ws:
            wrenches.append(ws)
    return imus, wrenches


def imu_array(imus) -> np.ndarray:
    return np.array([[m.gyro.x, m.gyro.y, m.gyro.z, m.accel.x, m.accel.y, m.accel.z,
                      m.mag.x, m.mag.y, m.mag.z] for m in imus])


def ft_array(wrenches, i: int) -> np.ndarray:
    return np.array([[w[i].fx, w[i].fy, w[i].fz, w[i].tx, w[i].ty, w[i].tz] for w in wrenches])


# -- error model statistics ------------------------------------------------------------------
def test_noise_std_and_bias_as_configured():
    nd, bias, rate = 2e-3, [0.01, -0.02, 0.03], 200.0
    cfg = config(**{**QUIET, **PLAIN, "imu.gyro.noise_density": nd, "imu.gyro.bias": bias,
                    "imu.accel.noise_rms": 0.05, "imu.accel.bias": 0.1,
                    "ft.force.noise_rms": [0.1, 0.2, 0.3], "ft.force.bias": [1.0, -1.0, 2.0],
                    "ft.assembly_mass_kg": 0.0})  # no inertial force of the turning rover
    n = 20_000
    imus, wrenches = run(SimSensors(cfg, EX1), n, yaw_rate=0.5)
    a = imu_array(imus)
    sigma = nd * math.sqrt(rate)  # the discrete std of a density at the sample rate
    gyro_err = a[:, 0:3] - [0.0, 0.0, 0.5]
    assert gyro_err.std(axis=0) == pytest.approx([sigma] * 3, rel=0.03)
    assert gyro_err.mean(axis=0) == pytest.approx(bias, abs=4 * sigma / math.sqrt(n))
    accel_err = a[:, 3:6] - [0.0, 0.0, G]
    assert accel_err.std(axis=0) == pytest.approx([0.05] * 3, rel=0.03)
    assert accel_err.mean(axis=0) == pytest.approx([0.1] * 3, abs=4 * 0.05 / math.sqrt(n))
    f = ft_array(wrenches, 2)[:, :3] - [5.0, 0.5, 59.0]
    assert f.std(axis=0) == pytest.approx([0.1, 0.2, 0.3], rel=0.03)
    assert f.mean(axis=0) == pytest.approx([1.0, -1.0, 2.0], abs=4 * 0.3 / math.sqrt(n))


def test_turn_on_bias_is_drawn_per_seed_and_per_wheel():
    cfg = config(**{**QUIET, "ft.force.bias_sigma": 0.5})
    offsets = np.array([SimSensors(msgspec.structs.replace(cfg, seed=s), EX1).ft.channels.turn_on_bias
                        for s in range(400)])
    assert offsets.shape == (400, 24)
    force = offsets.reshape(400, 4, 6)[:, :, :3]
    assert force.std() == pytest.approx(0.5, rel=0.1)
    assert np.all(offsets.reshape(400, 4, 6)[:, :, 3:] == 0.0)
    assert abs(np.corrcoef(force[:, 0, 0], force[:, 1, 0])[0, 1]) < 0.2  # wheels independent


def test_integrated_yaw_of_a_stationary_imu_drifts_as_the_bias_implies():
    bias, t_end, rate = 0.01, 30.0, 200.0
    cfg = config(**{"imu.gyro.bias": bias, "imu.gyro.bias_sigma": 0.0})
    gyro = cfg.imu.gyro
    imus, _ = run(SimSensors(cfg, EX1), int(t_end * rate))
    yaw = sum(m.gyro.z for m in imus) / rate
    sigma = math.sqrt(gyro.noise_density ** 2 * t_end + gyro.bias_rw ** 2 * t_end ** 3 / 3)
    assert yaw == pytest.approx(bias * t_end, abs=4 * sigma + 1e-9)


def test_yaw_drift_spread_over_seeds_matches_the_datasheet_model():
    """With the shipped MTi-3 values the drift after 20 s has the std the model predicts."""
    cfg = config()
    g, t_end, rate, seeds = cfg.imu.gyro, 20.0, cfg.imu.rate_hz, 60
    still = truth()
    finals = []
    for seed in range(seeds):
        imu = ImuModel(cfg.imu, np.random.SeedSequence(seed))
        ideal = imu.ideal(still)
        finals.append(sum(imu.channels.sample(ideal)[2] for _ in range(int(t_end * rate))) / rate)
    predicted = math.sqrt((g.bias_sigma * t_end) ** 2 + g.noise_density ** 2 * t_end
                          + g.bias_rw ** 2 * t_end ** 3 / 3)
    assert np.std(finals) == pytest.approx(predicted, rel=0.3)
    assert max(map(abs, finals)) < 0.04 / 2  # far below the controller's 0.04 rad deadband


def test_scale_error():
    cfg = config(**{**QUIET, "imu.gyro.scale_error": [0.0, 0.0, 0.02]})
    imus, _ = run(SimSensors(cfg, EX1), 10, yaw_rate=1.5)
    assert all(m.gyro.z == pytest.approx(1.02 * 1.5) for m in imus)


def test_saturation_clips_at_the_configured_range():
    cfg = config(**BEFORE)  # the sensor's axes the body's, nothing tared: reads exactly +-range
    huge = [wheel(fx=500.0, fy=-500.0, fz=1000.0, torque=-50.0) for _ in WHEELS]
    sensors = SimSensors(cfg, EX1)
    imus, wrenches = run(sensors, 50, yaw_rate=100.0, ax=-400.0, wheels=huge)
    assert all(m.gyro.z == cfg.imu.gyro.range for m in imus)
    assert all(m.accel.x == -cfg.imu.accel.range for m in imus)
    for i in range(len(WHEELS)):
        f = ft_array(wrenches, i)
        assert np.all(f[:, :3] == [80.0, -80.0, 240.0])
        assert np.all(f[:, 4] == 4.0)  # Ty = -torque = +50 N m, clipped
    assert sensors.ft.channels.saturations == 50 * 4 * 4
    assert sensors.imu.channels.saturations == 50 * 2


@pytest.mark.parametrize("offset", [[0.0, 0.0, 0.0], [0.05, 0.1, 0.02]])
def test_huge_finite_inputs_saturate_instead_of_overflowing(offset):
    cfg = config(**{**BEFORE, "ft.axle_offset_m": offset})  # noise, bias, resolution as shipped
    sensors = SimSensors(cfg, EX1)
    big = 1e307
    huge = [wheel(fx=big, fy=-big, fz=big, torque=big) for _ in WHEELS]
    imu, wrenches = sensors.step(truth(0, yaw_rate=-big, ax=big, ay=-big, wheels=huge))
    values = imu_array([imu])[0].tolist() + ft_array([wrenches], 0).tolist()[0]
    assert all(math.isfinite(v) for v in values)
    assert (imu.gyro.z, imu.accel.x, imu.accel.y) == (
        -cfg.imu.gyro.range, cfg.imu.accel.range, -cfg.imu.accel.range)
    torque = cfg.ft.torque.range
    for w in wrenches:
        assert (w.fx, w.fy, w.fz) == (80.0, -80.0, 240.0)
        assert w.ty == -torque  # Ty = -torque
        if offset[0]:  # p x F of the huge force saturates the other torques too
            side = 1.0 if SIDE[w.wheel] == "left" else -1.0  # p mirrored in y for a right wheel
            assert (w.tx, w.tz) == (side * torque, -side * torque)
    # a gain above 1 turns the largest float into inf: still the range, not an overflow
    cfg = config(**{**BEFORE, "imu.accel.scale_error": 0.5, "ft.force.scale_error": 0.5})
    imu, wrenches = SimSensors(cfg, EX1).step(truth(0, ax=-sys.float_info.max, wheels=[
        wheel(fx=sys.float_info.max) for _ in WHEELS]))
    assert imu.accel.x == -cfg.imu.accel.range
    assert all(w.fx == 80.0 for w in wrenches)


def test_quantisation_never_passes_the_range():
    # range 1.0 is not a whole number of 0.6 LSBs: 0.95 would round to 1.2
    channels = ChannelModel([quiet_triad(range=1.0, resolution=0.6)], 200.0,
                            np.random.SeedSequence(0))
    assert channels.sample([0.95, -0.95, 0.2]) == [1.0, -1.0, 0.0]
    assert channels.saturations == 0  # inside the range: rounded, not saturated
    assert channels.sample([7.0, -1e300, 0.4]) == [1.0, -1.0, 0.6]
    assert channels.saturations == 2


def test_outputs_are_quantised_to_the_resolution():
    cfg = config()
    imus, wrenches = run(SimSensors(cfg, EX1), 200, yaw_rate=0.3, ax=0.2)
    a = imu_array(imus)
    for cols, lsb in ((slice(0, 3), cfg.imu.gyro.resolution), (slice(3, 6), cfg.imu.accel.resolution),
                      (slice(6, 9), cfg.imu.mag.resolution)):
        counts = a[:, cols] / lsb
        assert np.allclose(counts, np.round(counts), atol=1e-6)
    f = ft_array(wrenches, 0)
    counts = f[:, :3] / [0.02, 0.02, 0.04]
    assert np.allclose(counts, np.round(counts), atol=1e-6)


# -- ideal readings: gravity, field, frames ------------------------------------------------------
def test_accelerometer_reads_specific_force_and_magnetometer_the_heading():
    cfg = config(**QUIET)
    sensors = SimSensors(cfg, EX1)
    bx, by, bz = cfg.imu.field_world_T
    for k, yaw in enumerate(np.linspace(-3.0, 3.0, 13)):
        imu, _ = sensors.step(truth(k * 5_000_000, yaw=float(yaw), ax=0.4, ay=-0.2))
        assert (imu.accel.x, imu.accel.y, imu.accel.z) == pytest.approx((0.4, -0.2, G))
        assert math.atan2(-imu.mag.y, imu.mag.x) == pytest.approx(yaw - math.atan2(by, bx))
        assert imu.mag.z == pytest.approx(bz)
        assert math.hypot(imu.mag.x, imu.mag.y) == pytest.approx(math.hypot(bx, by))


def test_ft_frame_turns_with_the_assembly_not_with_the_wheel():
    cfg = config()
    a = SimSensors(cfg, EX1)
    b = SimSensors(cfg, EX1)
    for k in range(100):  # the same forces, wheels spinning at very different speeds
        _, wa = a.step(truth(k * 5_000_000, wheels=[wheel(omega=0.0) for _ in WHEELS]))
        _, wb = b.step(truth(k * 5_000_000, wheels=[wheel(omega=50.0 + k) for _ in WHEELS]))
        assert wa == wb


def test_ft_wrench_at_an_offset_sensor_origin():
    cfg = config(**{**QUIET, **PLAIN, "ft.axle_offset_m": [0.01, 0.05, -0.02]})
    _, ws = SimSensors(cfg, EX1).step(truth(0, wheels=[wheel(fx=4.0, fy=1.0, fz=60.0, torque=1.5)
                                                  for _ in WHEELS]))
    for w in ws:
        py = 0.05 if SIDE[w.wheel] == "left" else -0.05
        px, pz = 0.01, -0.02
        assert (w.fx, w.fy, w.fz) == pytest.approx((4.0, 1.0, 60.0))
        assert w.tx == pytest.approx(py * 60.0 - pz * 1.0)
        assert w.ty == pytest.approx(pz * 4.0 - px * 60.0 - 1.5)  # -torque: a driving wheel
        assert w.tz == pytest.approx(px * 1.0 - py * 4.0)


# -- the sensor's mounting frame, cross-talk, offset, weight and tare ----------------------------
ROT_X = [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0]  # +90 deg about x: sensor z = body -y
HUB = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0]  # -90 deg about x: z along the axle, outboard
C, S = math.cos(0.3), math.sin(0.3)
TILTED = [C, -S, 0.0, S * C, C * C, -S, S * S, S * C, C]  # Rz(0.3) Rx(0.3): no zero entry


def test_a_known_wrench_reads_in_the_sensors_axes():
    cfg = config(**{**QUIET, **PLAIN, "ft.mount": ROT_X, "ft.axle_offset_m": [0.01, 0.05, -0.02]})
    wheels = [wheel(fx=4.0, fy=1.0, fz=60.0, torque=1.5) for _ in WHEELS]
    _, ws = SimSensors(cfg, EX1).step(truth(0, wheels=wheels))
    for w in ws:
        left = SIDE[w.wheel] == "left"
        py, px, pz = (0.05 if left else -0.05), 0.01, -0.02
        body = (4.0, 1.0, 60.0, py * 60.0 - pz * 1.0, pz * 4.0 - px * 60.0 - 1.5, px * 1.0 - py * 4.0)
        # left: sensor x, y, z = body x, z, -y; right (mirrored): body x, -z, y (z outboard)
        s = 1.0 if left else -1.0
        expected = (body[0], s * body[2], -s * body[1], body[3], s * body[5], -s * body[4])
        assert (w.fx, w.fy, w.fz, w.tx, w.ty, w.tz) == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("rover", [EX1, SIX], ids=["ex1", "six"])
def test_the_ft_reads_the_soil_force_minus_the_assemblys_inertial_force(rover):
    """Newton on the assembly beyond the sensor (mass m, wheel centre at (x_i, y_i)): the
    sensor reads F_soil - m a_i, a_i = (a_x - r^2 x_i, a_y - r^2 y_i) under a known body
    acceleration (a_x, a_y) and yaw rate r; noise-free, tared (the weight is gone)."""
    m, ax, ay, r = 2.5, -1.2, 0.4, 0.3
    cfg = config(**{**QUIET, **PLAIN, "ft.offset_sigma": [0.0] * 6, "ft.assembly_mass_kg": m})
    sensors = SimSensors(cfg, rover)
    wheels = [wheel(fx=-10.0, fy=2.0, fz=59.0, torque=-0.8) for _ in rover.wheels]
    _, ws = sensors.step(truth(0, yaw_rate=r, ax=ax, ay=ay, wheels=wheels))
    for w, spec in zip(ws, rover.wheels):
        fx, fy, fz = wheel_force(w, cfg.ft, spec)
        assert fx == pytest.approx(-10.0 - m * (ax - r * r * spec.x), abs=1e-9)
        assert fy == pytest.approx(2.0 - m * (ay - r * r * spec.y), abs=1e-9)
        assert fz == pytest.approx(59.0, abs=1e-9)
    # at rest (no acceleration) the soil force alone, whatever the mass
    _, ws = sensors.step(truth(5_000_000, wheels=wheels))
    assert all(wheel_force(w, cfg.ft, s)[0] == pytest.approx(-10.0, abs=1e-9)
               for w, s in zip(ws, rover.wheels))


@pytest.mark.parametrize("mount", [ROT_X, HUB, TILTED, None], ids=["rot-x", "hub", "tilted", "shipped"])
@pytest.mark.parametrize("rover", [EX1, SIX], ids=["ex1", "six"])
def test_wheel_force_undoes_the_mount_exactly(mount, rover):
    changes = {**QUIET, "ft.crosstalk": [0.0] * 6, "ft.axle_offset_m": [0.01, 0.05, -0.02]}
    if mount is not None:
        changes["ft.mount"] = mount
    cfg = config(**changes)  # offset and weight as shipped: the tare takes them out
    wheels = [wheel(fx=3.0 - i, fy=0.4 * i, fz=55.0 + 2 * i, torque=0.8) for i in range(rover.count)]
    _, ws = SimSensors(cfg, rover).step(truth(0, wheels=wheels))
    for w, t, spec in zip(ws, wheels, rover.wheels):
        assert wheel_force(w, cfg.ft, spec) == pytest.approx((t.fx, t.fy, t.fz), abs=1e-9)
    cfg = config(**{**BEFORE, **QUIET, "ft.mount": TILTED})  # nothing tared: exact to rounding
    _, ws = SimSensors(cfg, rover).step(truth(0, wheels=wheels))
    for w, t, spec in zip(ws, wheels, rover.wheels):
        assert wheel_force(w, cfg.ft, spec) == pytest.approx((t.fx, t.fy, t.fz), rel=1e-14, abs=1e-12)


def test_the_mount_is_a_rotation_and_a_right_wheel_mirrors_it():
    assert config().ft.mount == IDENTITY  # shipped: the sensor's axes are the body's
    hub = config(**{"ft.mount": HUB}).ft
    for side in ("left", "right"):
        r = np.array(ft_mount(hub, side))
        assert r @ r.T == pytest.approx(np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
        assert r[:, 2] == pytest.approx([0.0, 1.0 if side == "left" else -1.0, 0.0])  # z outboard
        assert r[:, 0] == pytest.approx([1.0, 0.0, 0.0])  # x forward
    data = msgspec.to_builtins(load_config("sensors.toml", SensorsConfig))
    for bad, what in (([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0], "determinant -1"),
                      ([1.0, 0.0, 0.0, 0.0, 0.9, 0.0, 0.0, 0.0, 1.0], "not orthonormal")):
        data["ft"]["mount"] = bad
        with pytest.raises(ConfigError, match=rf"s\.toml: mount: .*{what}.* - at `\$\.ft`"):
            from_dict(data, SensorsConfig, "s.toml")


def test_the_coupling_matrix_is_bounded_by_the_datasheet_level_and_fixed_per_seed():
    cfg = config()
    full = np.array(cfg.ft.ranges())
    level = np.array(cfg.ft.crosstalk)
    bound = level[:, None] * full[:, None] / full[None, :]  # C_ij <= crosstalk_i range_i / range_j
    first = SimSensors(cfg, SIX).ft
    seen = []
    for seed in range(20):
        ft = SimSensors(msgspec.structs.replace(cfg, seed=seed), SIX).ft
        for c in ft.coupling:
            off = ~np.eye(6, dtype=bool)
            assert np.all(np.diag(c) == 1.0)
            assert np.all(np.abs(c[off]) <= bound[off])
            seen.append(np.abs(c[off]) / bound[off])
            # a full-scale load on any one other axis: at most the level of full scale
            for j in range(6):
                load = np.zeros(6)
                load[j] = full[j]
                err = np.abs(c @ load - load)
                assert np.all(err <= level * full + 1e-12)
    assert np.max(seen) > 0.95 and np.mean(seen) == pytest.approx(0.5, abs=0.05)  # uniform
    again = SimSensors(cfg, SIX).ft
    assert all(np.array_equal(a, b) for a, b in zip(first.coupling, again.coupling))
    assert all(np.array_equal(a, b) for a, b in zip(first.offsets, again.offsets))
    first.reset()  # a new run keeps the sensor's calibration
    assert all(np.array_equal(a, b) for a, b in zip(first.coupling, again.coupling))
    other = SimSensors(msgspec.structs.replace(cfg, seed=1), SIX).ft
    assert not np.array_equal(first.coupling[0], other.coupling[0])
    assert not np.array_equal(first.coupling[0], first.coupling[1])  # per sensor
    # per sensor, whatever the wheel count: EX1's four sensors are the six-wheel rover's first four
    four = SimSensors(cfg, EX1).ft
    assert all(np.array_equal(a, b) for a, b in zip(four.coupling, first.coupling[:4]))


def test_the_crosstalk_reads_a_normal_load_on_the_other_channels():
    cfg = config(**{**QUIET, "ft.offset_sigma": [0.0] * 6, "ft.assembly_mass_kg": 0.0})
    sensors = SimSensors(cfg, EX1)
    _, ws = sensors.step(truth(0, wheels=[wheel(fx=0.0, fy=0.0, fz=60.0, torque=0.0) for _ in WHEELS]))
    for w, c, spec in zip(ws, sensors.ft.coupling, EX1.wheels):
        r = np.array(ft_mount(cfg.ft, spec.side))
        ideal = np.concatenate([r.T @ [0.0, 0.0, 60.0], np.zeros(3)])
        got = np.array([w.fx, w.fy, w.fz, w.tx, w.ty, w.tz])
        assert got == pytest.approx(c @ ideal, abs=1e-9)
        assert np.any(np.abs(got - ideal) > 1e-3)  # it does couple
        assert np.all(np.abs(got - ideal) <= np.array(cfg.ft.crosstalk) * cfg.ft.ranges())
        fx, fy, fz = wheel_force(w, cfg.ft, spec)
        assert fz == pytest.approx(60.0, rel=0.02) and abs(fx) < 2.0  # the error stays in it


def test_the_tare_removes_weight_and_offset_down_to_the_residual():
    base = {**QUIET, **PLAIN, "ft.offset_sigma": [1.6, 1.6, 4.8, 0.08, 0.08, 0.08],
            "ft.assembly_mass_kg": 2.0, "ft.axle_offset_m": [0.0, 0.03, 0.0]}
    unloaded = [wheel(fx=0.0, fy=0.0, fz=0.0, torque=0.0) for _ in WHEELS]
    sensors = SimSensors(config(**base), EX1)
    ft = sensors.ft
    weight = -2.0 * G
    for k, arm in enumerate(ft.arms):  # the untared reading: weight at the wheel centre + offset
        raw = ft.ideal(truth(0, wheels=unloaded))[6 * k:6 * k + 6]
        expected = np.array([0.0, 0.0, weight, arm[1] * weight, -arm[0] * weight, 0.0]) + ft.offsets[k]
        assert raw == pytest.approx(expected)
        assert np.any(np.abs(ft.offsets[k]) > 0.1)
    _, ws = sensors.step(truth(0, wheels=unloaded))  # tared: zero, no residual configured
    assert all(max(map(abs, (w.fx, w.fy, w.fz, w.tx, w.ty, w.tz))) < 1e-12 for w in ws)
    # with the residual: what is left is the channels' turn-on bias, bias + bias_sigma N(0, 1)
    cfg = config(**{**base, "ft.force.bias": [0.1, -0.2, 0.3], "ft.force.bias_sigma": 0.2,
                    "ft.torque.bias_sigma": 0.005})
    sensors = SimSensors(cfg, EX1)
    for _ in range(2):  # and again after a new run (stamps going back)
        _, ws = sensors.step(truth(0, wheels=unloaded))
        residual = np.array([[w.fx, w.fy, w.fz, w.tx, w.ty, w.tz] for w in ws]).ravel()
        assert residual == pytest.approx(sensors.ft.channels.turn_on_bias, abs=1e-12)
        _, ws = sensors.step(truth(5_000_000, wheels=unloaded))
    # resolution on: the tare is a whole number of LSBs, the outputs stay on the grid
    cfg = config(**{"ft.mount": HUB})
    sensors = SimSensors(cfg, EX1)
    tare = np.array(sensors.ft.tare_values).reshape(4, 6)
    assert np.allclose(tare[:, :3] / [0.02, 0.02, 0.04], np.round(tare[:, :3] / [0.02, 0.02, 0.04]))
    # fl's sensor y is body down: the weight reads +19.6 N there, plus the offset, cross-talk
    assert tare[0, 1] == pytest.approx(-weight + sensors.ft.offsets[0][1], abs=0.015 * 80.0 + 0.01)


def test_saturation_is_at_the_ranges_in_the_sensors_axes():
    cfg = config(**{**QUIET, "ft.mount": HUB, "ft.crosstalk": [0.0] * 6})  # shipped offset, weight
    sensors = SimSensors(cfg, EX1)
    ft = sensors.ft
    tare = np.array(ft.tare_values).reshape(4, 6)
    # 150 N of normal load: inside Fz's 240 N, beyond the sensor y axis' 80 N it lands on
    _, ws = sensors.step(truth(0, wheels=[wheel(fx=0.0, fy=0.0, fz=150.0, torque=0.0) for _ in WHEELS]))
    assert ft.channels.saturations == 4
    for k, w in enumerate(ws):
        left = SIDE[w.wheel] == "left"
        assert w.fy == -80.0 * (1 if left else -1) - tare[k, 1]  # the range, less the tare
    # 70 N less the 19.6 N of weight is inside: no saturation, the load read back
    _, ws = sensors.step(truth(5_000_000, wheels=[wheel(fx=0.0, fy=0.0, fz=70.0, torque=0.0)
                                                  for _ in WHEELS]))
    assert ft.channels.saturations == 4
    assert all(wheel_force(w, cfg.ft, spec)[2] == pytest.approx(70.0) for w, spec in zip(ws, EX1.wheels))
    # a lateral force of 200 N is within the sensor z axis' 240 N, a body-z sensor's 80 N would clip
    _, ws = sensors.step(truth(10_000_000, wheels=[wheel(fx=0.0, fy=200.0, fz=60.0, torque=0.0)
                                                   for _ in WHEELS]))
    assert ft.channels.saturations == 4
    assert all(wheel_force(w, cfg.ft, spec)[1] == pytest.approx(200.0) for w, spec in zip(ws, EX1.wheels))


@pytest.mark.parametrize("mount", [TILTED, HUB, None], ids=["tilted", "hub", "shipped"])
def test_no_nan_for_finite_inputs_however_large(mount):
    changes = {"ft.axle_offset_m": [0.05, 0.1, 0.02]}
    if mount is not None:
        changes["ft.mount"] = mount
    cfg = config(**changes)
    sensors = SimSensors(cfg, EX1)
    full = np.array(cfg.ft.ranges())
    big = sys.float_info.max
    cases = [(big, -big, big, big), (big, big, -big, -big), (-big, 0.0, big, 0.0), (1e300, -1e-300, 5.0, 0.0),
             (0.0, 0.0, 0.0, big), (1.0, 2.0, 3.0, 4.0)]
    for k, (fx, fy, fz, t) in enumerate(cases):
        _, ws = sensors.step(truth(k * 5_000_000, wheels=[wheel(fx=fx, fy=fy, fz=fz, torque=t)
                                                          for _ in WHEELS]))
        tare = np.array(sensors.ft.tare_values).reshape(4, 6)
        for i, (w, spec) in enumerate(zip(ws, EX1.wheels)):
            v = np.array([w.fx, w.fy, w.fz, w.tx, w.ty, w.tz])
            assert np.all(np.isfinite(v)) and np.all(np.abs(v + tare[i]) <= full + 1e-9)
            assert all(math.isfinite(f) for f in wheel_force(w, cfg.ft, spec))
    # the scaling of huge loads keeps their direction: the same channels saturate, same signs
    _, ws = sensors.step(truth(len(cases) * 5_000_000, wheels=[wheel(fx=big, fy=0.0, fz=0.0, torque=0.0)
                                                               for _ in WHEELS]))
    for w, spec in zip(ws, EX1.wheels):
        r = np.array(ft_mount(cfg.ft, spec.side))
        sensor_x = r.T @ [1.0, 0.0, 0.0]  # body x in the sensor's axes
        tare = np.array(sensors.ft.tare_values).reshape(4, 6)[EX1.names.index(w.wheel)]
        got = np.array([w.fx, w.fy, w.fz]) + tare[:3]
        for axis in range(3):
            if abs(sensor_x[axis]) > 0.01:
                assert got[axis] == pytest.approx(math.copysign(full[axis], sensor_x[axis]))


def test_ft_config_bounds_name_the_field(tmp_path):
    data = msgspec.to_builtins(load_config("sensors.toml", SensorsConfig))
    for path, bad, what in (("ft.crosstalk", [0.2] * 6, r"\$\.ft\.crosstalk\[0\]"),
                            ("ft.offset_sigma", [1.0, 1.0, 600.0, 0.0, 0.0, 0.0],
                             r"offset_sigma 600.0 on Fz is beyond the range \+-580.0 - at `\$\.ft`"),
                            ("ft.assembly_mass_kg", -1.0, r"\$\.ft\.assembly_mass_kg"),
                            ("ft.mount", [1.0] * 8, r"\$\.ft\.mount")):
        with pytest.raises(ConfigError, match=r"^s\.toml: .*" + what):
            from_dict(_set(data, path, bad), SensorsConfig, "s.toml")


# -- rates, stamps, seeds --------------------------------------------------------------------
def test_rates_and_stamps_are_exact():
    cfg = config(**{"imu.rate_hz": 100.0, "ft.rate_hz": 40.0})
    sensors = SimSensors(cfg, EX1)
    imus, wrenches = run(sensors, 2000, start_ns=5_000_000)  # truth at 200 Hz from 5 ms
    assert [m.stamp_ns for m in imus] == list(range(10_000_000, 10_000_000_001, 10_000_000))
    assert [m.seq for m in imus] == list(range(1000))
    assert [w[0].stamp_ns for w in wrenches] == list(range(25_000_000, 10_000_000_001, 25_000_000))
    for i, name in enumerate(WHEELS):
        assert [w[i].wheel for w in wrenches] == [name] * len(wrenches)
        assert [w[i].seq for w in wrenches] == list(range(len(wrenches)))
    full = SimSensors(config(), EX1)  # the defaults: one IMU and four Wrench per truth
    imus, wrenches = run(full, 100)
    assert len(imus) == len(wrenches) == 100
    assert [m.stamp_ns for m in imus] == [k * 5_000_000 for k in range(100)]


def test_rate_schedule_non_integer_period():
    r = RateSchedule(30.0)
    due = [s for s in range(0, 1_000_000_001, 5_000_000) if r.due(s)]
    assert len(due) == 31  # 0 .. 1 s inclusive at 30 Hz
    assert all(s >= k * 1e9 / 30 and s - k * 1e9 / 30 < 5_000_000 for k, s in enumerate(due))
    assert not r.due(due[-1])  # a repeated stamp is never due twice


def test_same_seed_same_samples_and_a_rerun_repeats_them():
    cfg = config()
    a, b = SimSensors(cfg, EX1), SimSensors(cfg, EX1)
    first = run(a, 600, yaw_rate=0.1)
    assert first == run(b, 600, yaw_rate=0.1)
    other = run(SimSensors(msgspec.structs.replace(cfg, seed=cfg.seed + 1), EX1), 600, yaw_rate=0.1)
    assert imu_array(first[0]).tolist() != imu_array(other[0]).tolist()
    again = run(a, 600, yaw_rate=0.1)  # the plant starts a new run at stamp 0: same noise
    assert a.restarts == 1
    assert imu_array(again[0]).tolist() == imu_array(first[0]).tolist()
    assert [m.seq for m in again[0]] == list(range(600, 1200))  # seq never resets


def test_imu_noise_does_not_depend_on_the_ft_rate():
    a = run(SimSensors(config(), EX1), 300)[0]
    b = run(SimSensors(config(**{"ft.rate_hz": 25.0}), EX1), 300)[0]
    assert a == b


def test_a_truth_with_another_wheel_count_is_a_bad_truth_and_changes_nothing():
    sensors = SimSensors(config(), EX1)
    first = sensors.step(truth(0))
    for wheels in ([wheel()] * 3, [wheel()] * 6):
        with pytest.raises(BadTruth, match=f"Truth has {len(wheels)} wheels, rover EX1 has 4") as err:
            sensors.step(truth(5_000_000, wheels=wheels))
        assert err.value.code == "wheel_count"
    assert (sensors.imu_seq, sensors.ft_seq, sensors.last_stamp_ns) == (1, [1] * 4, 0)
    imu, ws = sensors.step(truth(5_000_000))  # the stream goes on where it was
    assert imu.seq == 1 and [w.seq for w in ws] == [1] * 4 and first[0].seq == 0
    with pytest.raises(BadTruth, match="rover six-wheel has 6"):
        SimSensors(config(), SIX).step(truth(0))


def test_truth_handler_core_is_fast():
    sensors = SimSensors(config(), EX1)
    truths = [truth(k * 5_000_000, yaw_rate=0.1) for k in range(4000)]
    t0 = time.perf_counter()
    for t in truths:
        sensors.step(t)
    per_step_us = (time.perf_counter() - t0) / len(truths) * 1e6
    assert per_step_us < 150  # about 15 us on the 2-core dev machine; generous for CI


# -- configuration ---------------------------------------------------------------------------
def test_shipped_config_and_errors_name_file_and_field(tmp_path):
    cfg = load_config("sensors.toml", SensorsConfig)
    assert cfg.imu.rate_hz == 200.0 and cfg.ft.rate_hz == 200.0
    assert cfg.imu.gyro.noise_density == pytest.approx(0.007 * math.pi / 180)
    assert cfg.imu.gyro.range == pytest.approx(2000 * math.pi / 180)
    assert cfg.imu.accel.noise_density == pytest.approx(120e-6 * G, rel=1e-5)
    text = (load_config.__globals__["config_path"]("sensors.toml")).read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("noise_density = 1.2217305e-4", "noise_densty = 1.2217305e-4"))
    with pytest.raises(ConfigError, match=r"bad\.toml.*noise_densty"):
        load_config(bad, SensorsConfig)
    bad.write_text(text.replace("rate_hz = 200.0   ", "rate_hz = -5.0   ", 1))
    with pytest.raises(ConfigError, match=r"bad\.toml.*imu\.rate_hz"):
        load_config(bad, SensorsConfig)
    bad.write_text(text.replace("range = [290.0, 290.0, 580.0]", "range = [290.0, 580.0]"))
    with pytest.raises(ConfigError, match=r"ft\.force\.range"):
        load_config(bad, SensorsConfig)


def test_the_shipped_ft_reads_the_drives_torque_and_a_clean_paper_run_never_saturates_it():
    """The F/T carries the soil's torque about the axle (Ty), which a wheel pushing at its drive's
    limit makes the drive's torque: the shipped torque range is above EX1's peak drive torque,
    and the paper's 10 m deceleration-only run (in process, the services' cores, as `rover up`
    runs them) saturates no channel of any wheel. With the Mini40 SI-80-4 (+-4 N m) shipped
    before, the rear left wheel's re-acceleration after each correction (4.3 N m) and the
    spin-up (6.1 N m on every wheel) saturated Ty 60-70 times a run."""
    from services.lab.closed_loop import sensors_for, simulate
    from services.plant.params import load_vehicle
    from services.plant.scenario import load_scenario

    shipped = load_config("sensors.toml", SensorsConfig).ft
    assert min(triad(shipped.torque.range)) > load_vehicle().motor.peak_torque
    scenario = load_scenario("scenarios/paper.toml")
    record = simulate(scenario, mode="decel", distance_m=10.0)
    assert record.truths[-1].pose.x > 9.5  # the whole run
    sensors = SimSensors(sensors_for(scenario.seed), EX1)  # the run's sensors, re-played
    for t in record.truths:
        sensors.step(t)
    assert sensors.ft.channels.samples * EX1.count == len(record.wrenches)  # every sample
    assert sensors.ft.channels.saturations == 0


def test_command_line_overrides_seed_and_rates():
    parser = argparse.ArgumentParser()
    node.configure(parser)
    cfg, rover = node.load(parser.parse_args(["--seed", "42", "--imu-rate", "100", "--ft-rate", "50",
                                              "--imu-port", "/dev/ttyACM3"]))
    assert rover == EX1  # the default rover file
    assert (cfg.seed, cfg.imu.rate_hz, cfg.ft.rate_hz) == (42, 100.0, 50.0)
    assert cfg.hw.imu.options["port"] == "/dev/ttyACM3"
    assert cfg.hw.imu.options["baudrate"] == 921600
    with pytest.raises(SystemExit):
        parser.parse_args(["--imu-rate", "0"])


# -- EX1's noise streams: the same samples as the code before the rover file ---------------------
def recorded_truths(n: int, wheel_count: int = 4):
    """The fixed truth sequence the reference numbers below were recorded on."""
    for k in range(n):
        stamp = (k + 1) * 5_000_000
        t = stamp * 1e-9
        wheels = [WheelTruth(slip=0.1, slip_angle=0.0, sinkage=0.01,
                             fx=(7.5 - 3.0 * i) + math.sin(0.05 * k + i),
                             fy=0.5 * i - 0.3 * math.cos(0.03 * k),
                             fz=55.0 + 2.0 * i + math.sin(0.02 * k * (i + 1)),
                             torque=1.0 + 0.1 * i + 0.05 * math.sin(0.07 * k),
                             omega=5.0, entrapped=False) for i in range(wheel_count)]
        yield Truth(stamp_ns=stamp, seq=k, pose=Pose(x=0.5 * t, y=0.01 * math.sin(t), yaw=0.2 * t),
                    twist=Twist(vx=0.5, vy=0.0, yaw_rate=0.2 + 0.05 * math.sin(0.1 * k),
                                ax=0.3 * math.cos(0.04 * k), ay=-0.1),
                    wheels=wheels, stuck=False, done=False)


def recorded_rows(sensors: SimSensors, n: int, wheel_count: int = 4):
    imu_rows, ft_rows = [], []
    for tr in recorded_truths(n, wheel_count):
        imu, ws = sensors.step(tr)
        if imu is not None:
            imu_rows.append((imu.stamp_ns, imu.seq, imu.gyro.x, imu.gyro.y, imu.gyro.z, imu.accel.x,
                             imu.accel.y, imu.accel.z, imu.mag.x, imu.mag.y, imu.mag.z))
        ft_rows += [(w.wheel, w.stamp_ns, w.seq, w.fx, w.fy, w.fz, w.tx, w.ty, w.tz) for w in ws]
    return imu_rows, ft_rows


# Recorded from services.sensors at commit 2caa2b2 (four wheels fixed in the code, WHEELS =
# fl, fr, rl, rr) on recorded_truths(600) with configs/sensors.toml of that commit: sha256 of
# repr() of the rows of recorded_rows, and a few of the values themselves.
EX1_BEFORE = {
    (0, None): ("e89bfe68bf68f833b3470c2a3e9b6bd21494d76e318a92a7f578d0afb97a0b9b",
                "6cf0f861a437093d26d268e437f33c752c23c1bbf149afe1dc3c75b754da0339"),
    (7, None): ("a58e61a5ce02c5bddd23716eae4dd90dba3827f5e555330f67fd00aec4b590d6",
                "9bc5f106246845a11fd37d7e09e6e910cf17738d07f7d8c7b876f1836c324c32"),
    (3, (0.01, 0.05, -0.02)): ("e74019d292f66100b9e2ef44c99a9d952595110538329cea4b0fcd84e78c864f",
                               "4915effc4bc589010d24a22f3366d8bd76099a29d80879e04a1d129c8ed14bde"),
}


@pytest.mark.parametrize("seed, offset", sorted(EX1_BEFORE, key=str))
def test_ex1_gives_the_same_imu_and_ft_samples_as_the_four_wheel_code(seed, offset):
    changes = {**BEFORE, "ft.axle_offset_m": list(offset)} if offset else BEFORE
    cfg = msgspec.structs.replace(config(**changes), seed=seed)
    imu_rows, ft_rows = recorded_rows(SimSensors(cfg, EX1), 600)
    assert len(imu_rows) == 600 and len(ft_rows) == 2400
    digest = lambda rows: hashlib.sha256(repr(rows).encode()).hexdigest()  # noqa: E731
    assert (digest(imu_rows), digest(ft_rows)) == EX1_BEFORE[(seed, offset)]
    if seed == 0:  # the same, readable
        assert imu_rows[599] == (3_000_000_000, 599, 0.0021305288, -0.0021305288, 0.19068232759999998,
                                 0.119710075, -0.076614448, 9.76834212, 2.5149999999999998e-05,
                                 -1.725e-05, -3.5725e-05)
        assert ft_rows[-1] == ("rr", 3_000_000_000, 599, -0.56, 1.26, 60.160000000000004,
                               0.009000000000000001, -1.2515, 0.0075)
    if offset:  # a right wheel's arm is mirrored in y: Tx = py Fz - pz Fy < 0
        assert ft_rows[1] == ("fr", 5_000_000, 0, 5.68, 0.02, 57.04, -2.849, -1.7770000000000001, 0.264)


# -- a six-wheel rover: one F/T sensor per wheel of the rover file -------------------------------
def test_six_wheels_give_six_named_wrenches_mounted_by_side():
    cfg = config(**{**QUIET, **PLAIN, "ft.axle_offset_m": [0.01, 0.05, -0.02]})
    sensors = SimSensors(cfg, SIX)
    assert sensors.wheels == ("fl", "fr", "ml", "mr", "rl", "rr")
    wheels = [wheel(fx=1.0 + i, fy=0.1 * i, fz=50.0 + i, torque=0.5 + 0.1 * i) for i in range(6)]
    imu, ws = sensors.step(truth(0, wheels=wheels))
    assert imu is not None and [w.wheel for w in ws] == list(SIX.names)
    assert {Keys().ft(w.wheel) for w in ws} == {f"rover/ex1/ft/{n}" for n in SIX.names}
    px, pz = 0.01, -0.02
    for w, t, spec in zip(ws, wheels, SIX.wheels):
        py = 0.05 if spec.side == "left" else -0.05
        assert (w.fx, w.fy, w.fz) == pytest.approx((t.fx, t.fy, t.fz))
        assert w.tx == pytest.approx(py * t.fz - pz * t.fy)
        assert w.ty == pytest.approx(pz * t.fx - px * t.fz - t.torque)
        assert w.tz == pytest.approx(px * t.fy - py * t.fx)
    _, ws = sensors.step(truth(5_000_000, wheels=wheels))
    assert [w.seq for w in ws] == [1] * 6


def test_six_wheels_have_independent_turn_on_offsets():
    cfg = config(**{**QUIET, "ft.force.bias_sigma": 0.5})
    offsets = np.array([SimSensors(msgspec.structs.replace(cfg, seed=s), SIX).ft.channels.turn_on_bias
                        for s in range(300)]).reshape(300, 6, 6)
    assert offsets[:, :, :3].std() == pytest.approx(0.5, rel=0.1)
    corr = np.corrcoef(offsets[:, :, 0].T)  # Fx offsets of the six wheels
    assert np.all(np.abs(corr[~np.eye(6, dtype=bool)]) < 0.25)


def test_imu_noise_does_not_depend_on_the_wheel_count():
    """The IMU has its own stream: a six-wheel rover's IMU reads what EX1's does."""
    cfg = config()
    four = recorded_rows(SimSensors(cfg, EX1), 300)[0]
    six = recorded_rows(SimSensors(cfg, SIX), 300, wheel_count=6)[0]
    assert four == six


# -- the IMU rate against the controller's ------------------------------------------------------
def test_imu_rate_must_be_a_whole_multiple_of_the_control_rate():
    assert check_imu_rate(200.0, 50.0) == 4
    assert check_imu_rate(50.0, 50.0) == 1
    assert check_imu_rate(150.0, 50.0, "a.toml", "b.toml") == 3
    with pytest.raises(ConfigError, match=r"^configs/sensors\.toml imu\.rate_hz 190 is not a whole "
                                          r"multiple of configs/controller\.toml controller\.rate_hz 50$"):
        check_imu_rate(190.0, 50.0)
    for imu, control in ((25.0, 50.0), (200.0, 40.0 / 3 * 2), (100.0, 0.0), (math.nan, 50.0)):
        with pytest.raises(ConfigError, match=r"s\.toml imu\.rate_hz .* c\.toml controller\.rate_hz"):
            check_imu_rate(imu, control, "s.toml", "c.toml")
    shipped = load_config("sensors.toml", SensorsConfig)
    controller = load_config("controller.toml", dict)
    assert check_imu_rate(shipped.imu.rate_hz, controller["controller"]["rate_hz"]) >= 1


# -- the file is the one owner of its values, each bounded --------------------------------------
def _leaves(data: dict, prefix: str = ""):
    for key, value in data.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and path != "hw.imu.options":  # a driver's options: its own
            yield from _leaves(value, path + ".")
        else:
            yield path, value


def _set(data: dict, path: str, value) -> dict:
    import copy

    data = copy.deepcopy(data)
    *parents, leaf = path.split(".")
    target = data
    for name in parents:
        target = target[name]
    target[leaf] = value
    return data


def _shipped() -> dict:
    import tomllib

    return tomllib.loads(config_path("sensors.toml").read_text())


def test_no_value_of_the_shipped_file_has_a_struct_default():
    def field(type_, path):
        for name in path.split("."):
            info = {f.name: f for f in msgspec.structs.fields(type_)}[name]
            type_ = info.type
        return info

    for path, _ in _leaves(_shipped()):
        info = field(SensorsConfig, path if not path.startswith("hw.imu.options") else "hw.imu.options")
        assert info.default is msgspec.NODEFAULT and info.default_factory is msgspec.NODEFAULT, path


def test_every_value_is_bounded_and_an_extreme_one_is_refused_naming_the_field():
    data = _shipped()
    numbers = [(p, v) for p, v in _leaves(data) if not isinstance(v, (str, bool))]
    assert len(numbers) > 40
    for path, value in numbers:
        extremes = (-1, 2**64) if isinstance(value, int) else (-1e12, 1e12)
        refused = []
        for extreme in extremes:
            bad = [extreme] * len(value) if isinstance(value, list) else extreme
            try:
                from_dict(_set(data, path, bad), SensorsConfig, "s.toml")
            except ConfigError as exc:
                parent, name = path.rsplit(".", 1) if "." in path else ("", path)
                # the field's path, or (a check across its table) the table's and its name
                assert str(exc).startswith("s.toml: ") and (f"$.{path}" in str(exc) or (
                    f"$.{parent}`" in str(exc) and name in str(exc))), (path, exc)
                refused.append(extreme)
        assert refused, f"{path}: no bound refuses {extremes}"
    for path, bad, what in (("imu.gyro.bias", 40.0, "bias 40.0 on axis x is beyond the range"),
                            ("ft.force.resolution", [0.02, 0.02, 600.0], "resolution 600.0 on axis z"),
                            ("imu.gravity", 0.0, "imu.gravity"), ("imu.rate_hz", 2e4, "imu.rate_hz")):
        with pytest.raises(ConfigError, match=what):
            from_dict(_set(data, path, bad), SensorsConfig, "s.toml")
