"""The heading controller of the paper: its config, heading estimate and tick logic.

Matsuoka et al., "Path-Following Control and Terramechanics Analysis for Planetary Rovers
Under Wheel-to-Wheel Traction Asymmetry", equations 1-4 (heading, error, deadband, input);
the laws that turn the input into side speeds (equation 5 and the baselines) are in
services.controller.laws. Without a path the reference heading is the config's psi_ref and
the heading is the integrated yaw rate from the start (the paper); with a path
(services.controller.guidance) psi_ref(t) comes from line-of-sight guidance on a pose
stream, and the heading is the start heading plus the integrated yaw rate.

No zenoh and no wall clock of its own: time is the IMU samples'
stamps, and the IMU watchdog's clock is injected (:class:`WatchedController`).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Annotated, Callable, NamedTuple

import msgspec
from msgspec import Meta

from schemas.messages import STOP, ControllerStatus, Imu, WheelCommand, WheelState
from services.config import ConfigError, NonNegative, Positive, PositiveInt, load_config
from services.controller.guidance import Guidance, Reference, wrap
from services.controller.laws import LAWS, Limits, Measured, deadband
from services.controller.measured_laws import (DynamicVrefParams, HybridParams, MeasureConfig,
                                               SlipEkfParams)
from services.rover import Rover
from services.watchdog import Watchdog

__all__ = [
    "ControllerConfig", "load_controller_config", "check_top_speed", "HeadingEstimator",
    "HeadingController", "WatchedController", "Tick", "Rejected", "PoseSpeed", "WheelSpeeds",
]

# Bounds of the fields that have no shared bound type. Chosen: a control loop above 1 kHz
# would give periods a consumer-grade IMU cannot serve; a reference heading is an angle.
RateHz = Annotated[float, Meta(gt=0, le=1000)]
Angle = Annotated[float, Meta(ge=-math.pi, le=math.pi)]
LawName = Annotated[str, Meta(pattern=r"^[a-z][a-z0-9_-]{0,31}$")]


class ControllerConfig(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The ``[controller]`` section of configs/controller.toml, the one owner of every value
    here (no defaults: the file sets them all, each with its source). Units: rates [Hz],
    angles [rad], speeds [m/s], gain [m/(s rad)], times [s]. The top speed is the rover
    file's ``[body] top_speed`` (checked against v_ref where the rover is known:
    :func:`check_top_speed`)."""

    mode: LawName  # a key of services.controller.laws.LAWS
    rate_hz: RateHz  # control loop on the IMU clock
    theta_db: NonNegative  # deadband of equation 3
    kp: NonNegative  # proportional gain of equation 4
    v_ref: NonNegative  # reference speed
    v_min: NonNegative  # floor of a driving wheel
    psi_ref: Angle  # reference heading
    imu_timeout_s: Positive  # wall time without IMU samples before the wheels stop
    max_yaw_rate: Positive  # samples beyond this are rejected
    max_gap_s: Positive  # IMU-clock gap not integrated across
    resync_after: PositiveInt  # consecutive far-jumped samples that start a new timeline
    # the laws that measure (services.controller.measured_laws): [controller.<section>]
    measure: MeasureConfig
    hybrid: HybridParams
    dynamic_vref: DynamicVrefParams
    slip_ekf: SlipEkfParams

    def __post_init__(self) -> None:
        if self.mode not in LAWS:
            raise ValueError(f"unknown mode {self.mode!r} (one of {', '.join(LAWS)}) - at `$.mode`")
        if 0 < self.v_ref < self.v_min:  # a driving wheel would run below the floor
            raise ValueError(f"v_ref {self.v_ref} below v_min {self.v_min} - at `$.v_ref`")
        if self.mode == "decel" and 0 < self.v_ref == self.v_min:  # the floor pins both sides
            raise ValueError(f"v_ref {self.v_ref} at v_min {self.v_min}: deceleration-only "
                             "control has no room to slow a side - at `$.v_ref`")

    @property
    def period_ns(self) -> int:
        """The control period on the IMU clock [ns]."""
        return round(1e9 / self.rate_hz)


def load_controller_config(name: str | Path = "controller.toml") -> ControllerConfig:
    """The ``[controller]`` section of ``name`` (a path, or a name under configs/); a bad
    file is a ConfigError naming the file and the field."""
    return load_config(name, ControllerConfig, "controller")


def check_top_speed(config: ControllerConfig, rover: Rover, config_origin: str = "controller config",
                    rover_origin: str | None = None) -> None:
    """ConfigError unless v_ref is within the rover's top speed (the one owner of top speed
    is the rover file's ``[body] top_speed``); the message names both files and fields."""
    top = rover.body.top_speed
    if config.v_ref > top:
        rover_origin = rover_origin or f"rover {rover.name}"
        raise ConfigError(f"{config_origin} v_ref {config.v_ref} above {rover_origin} "
                          f"body.top_speed {top}")


class Rejected(ValueError):
    """An IMU sample the controller will not use; ``code`` says why."""

    def __init__(self, code: str, reason: str):
        super().__init__(reason)
        self.code = code


class HeadingEstimator:
    """Equation 1: psi = integral of the yaw rate over the samples' own stamps [rad].

    Trapezoidal between consecutive samples, so uneven spacing and dropped samples are
    integrated exactly for piecewise-linear rates. A duplicated stamp is ignored; a gap
    longer than ``max_gap_ns`` is not integrated across (the heading is held). A sample off
    the timeline, older than the newest (``stamp_backwards``: out of order) or a far jump
    ahead (``stamp_jump``), is rejected, and only ``resync_after`` consecutive samples
    continuing each other there start a new timeline (the heading held across), forwards or
    backwards alike: a spoofer's burst of far-future samples can move the timeline, but
    when it stops, the real stream, continuing behind it, takes the timeline back after
    ``resync_after`` samples instead of being rejected as going backwards for good.
    """

    def __init__(self, max_gap_ns: int, resync_after: int = 5):
        self.max_gap_ns = max_gap_ns
        self.resync_after = resync_after
        self.psi = 0.0
        self.last_stamp_ns: int | None = None
        self._last_rate = 0.0
        self._jumped: list[int] = []
        self._stalled = False

    def after_stall(self) -> None:
        """The stream stalled (wall clock): a far jump when it returns starts the new
        timeline at once (no stamp_jump rejections); a short gap is integrated as usual."""
        self._stalled = True

    def update(self, stamp_ns: int, yaw_rate: float) -> bool:
        """Integrate one sample. Returns False for a duplicate; raises Rejected."""
        last = self.last_stamp_ns
        if last is not None and stamp_ns == last:
            return False
        integrate = last is not None
        backwards = last is not None and stamp_ns < last
        if backwards or (last is not None and stamp_ns - last > self.max_gap_ns):
            if backwards or not self._stalled:  # after a stall a jump ahead is taken at once
                continuing = not self._jumped or 0 < stamp_ns - self._jumped[-1] <= self.max_gap_ns
                self._jumped = (self._jumped if continuing else []) + [stamp_ns]
                if len(self._jumped) < self.resync_after:
                    if backwards:
                        raise Rejected("stamp_backwards", f"IMU stamp {stamp_ns} ns is "
                                       f"{last - stamp_ns} ns older than the newest")
                    raise Rejected("stamp_jump",
                                   f"IMU stamp jumped {(stamp_ns - last) * 1e-9:.3f} s ahead")
            integrate = False  # a new timeline: the gap is not integrated across
        self._jumped = []
        self._stalled = False
        if integrate:
            self.psi += 0.5 * (yaw_rate + self._last_rate) * (stamp_ns - last) * 1e-9
        self.last_stamp_ns = stamp_ns
        self._last_rate = yaw_rate
        return True


class WheelSpeeds:
    """The wheel states a controller has received, per side the mean measured rim speed
    [m/s] (WheelState ``v_rim``); a tick uses the newest at least ``delay_ns`` older than
    its stamp (:meth:`at`). A state of another wheel count, out of order or not finite is
    refused (:meth:`on_state` False, counted in :attr:`rejected`)."""

    def __init__(self, rover: Rover, delay_ns: int):
        self.left, self.right = rover.indices("left"), rover.indices("right")
        self.count = rover.count
        self.delay_ns = delay_ns
        self._states: list[tuple[int, float, float]] = []
        self.rejected = 0

    def on_state(self, state: WheelState) -> bool:
        rim = state.v_rim
        if (len(rim) != self.count or not all(math.isfinite(v) for v in rim)
                or (self._states and state.stamp_ns <= self._states[-1][0])):
            self.rejected += 1
            return False
        self._states.append((state.stamp_ns, sum(rim[i] for i in self.left) / len(self.left),
                             sum(rim[i] for i in self.right) / len(self.right)))
        return True

    def at(self, stamp_ns: int) -> tuple[float, float] | None:
        """(left, right) mean rim speed [m/s] for the tick of ``stamp_ns``, None before any."""
        wanted = stamp_ns - self.delay_ns
        k = next((i for i in range(len(self._states) - 1, -1, -1)
                  if self._states[i][0] <= wanted), None)
        if k is None:
            return None
        del self._states[:k]  # older states are never wanted again
        return self._states[0][1], self._states[0][2]


class PoseSpeed:
    """Speeds from the poses the guidance used, over the last ``window_ns``: over ground
    (the chord from the oldest to the newest [m/s]) and along the path (the along-track
    distance gained [m/s]); None until the poses span half the window."""

    def __init__(self, window_ns: int):
        self.window_ns = window_ns
        self._poses: list[tuple[int, float, float, float]] = []

    def on_reference(self, ref: Reference) -> None:
        if ref.pose_stamp_ns < 0 or (self._poses and ref.pose_stamp_ns <= self._poses[-1][0]):
            return
        self._poses.append((ref.pose_stamp_ns, ref.x, ref.y, ref.along))
        while self._poses[-1][0] - self._poses[0][0] > self.window_ns:
            self._poses.pop(0)

    def speeds(self) -> tuple[float | None, float | None]:
        if not self._poses:
            return None, None
        (t0, x0, y0, a0), (t1, x1, y1, a1) = self._poses[0], self._poses[-1]
        span = (t1 - t0) * 1e-9
        if span < 0.5 * self.window_ns * 1e-9:
            return None, None
        return math.hypot(x1 - x0, y1 - y0) / span, (a1 - a0) / span


class HeadingController:
    """The controller of one run on one rover: feed it IMU samples, get a command on each tick.

    A tick is due on the first sample at or after each multiple of the control period on
    the IMU clock; the command answers that sample's stamp and carries one speed per wheel
    of ``rover`` (its file's order): the law's left speed on the left wheels, the right
    speed on the right. The kinematic ceiling is the rover's ``[body] top_speed``.

    With ``guidance`` (a path to follow) positions come in through :meth:`on_pose`; a tick
    whose pose has not arrived yet (:meth:`Guidance.ready`) is held as :attr:`pending`
    (on_imu returns None) until :meth:`on_pose` brings it or the shell calls
    :meth:`complete` (after ``[guidance] pose_wait_s``): the decision is the same whichever
    of the truth and the IMU sample of a stamp came first.
    """

    def __init__(self, config: ControllerConfig, rover: Rover, guidance: Guidance | None = None):
        check_top_speed(config, rover)
        self.config = config
        self.guidance = guidance
        self.pending: tuple[int, float] | None = None  # (stamp, psi) of a tick awaiting its pose
        self.rover = rover
        self.mode: str = config.mode
        self.law = LAWS[config.mode]
        self.limits = Limits(config.v_ref, config.v_min, rover.body.top_speed)
        self.policy = self.law.start(config, self.limits, rover) if self.law.start else None
        self.wheels = WheelSpeeds(rover, round(config.measure.wheel_delay_s * 1e9))
        self.pose_speed = PoseSpeed(round(config.measure.speed_window_s * 1e9))
        self.heading = HeadingEstimator(round(config.max_gap_s * 1e9), config.resync_after)
        self.period_ns = config.period_ns  # the control period on the IMU clock [ns]
        self.samples = 0
        self.rejected = 0
        self.tick = 0
        self.last_reference = None  # the guidance's Reference of the last tick
        self._last_tick_index: int | None = None
        self.last_status: ControllerStatus | None = None

    def on_imu(self, imu: Imu) -> tuple[WheelCommand, ControllerStatus] | None:
        """Use one sample; on a tick return (command, status). Raises Rejected."""
        yaw_rate = imu.gyro.z
        try:
            if not math.isfinite(yaw_rate) or abs(yaw_rate) > self.config.max_yaw_rate:
                raise Rejected("out_of_range", f"yaw rate {yaw_rate!r} rad/s beyond "
                               f"+-{self.config.max_yaw_rate} rad/s")
            if imu.stamp_ns < 0:
                raise Rejected("stamp_negative", f"IMU stamp {imu.stamp_ns} ns is negative")
            newest = self.heading.last_stamp_ns or 0
            if not self.heading.update(imu.stamp_ns, yaw_rate):
                return None
        except Rejected:
            self.rejected += 1
            raise
        self.samples += 1
        if self.heading.last_stamp_ns < newest:  # the timeline was taken back: tick on it
            self._last_tick_index = None
        tick_index = imu.stamp_ns // self.period_ns
        if self._last_tick_index is not None and tick_index <= self._last_tick_index:
            return None
        self._last_tick_index = tick_index
        if self.guidance is not None and not self.guidance.ready(imu.stamp_ns):
            self.pending = (imu, self.heading.psi)  # replaces an unanswered one
            return None
        self.pending = None
        return self._decide(imu, self.heading.psi)

    def on_pose(self, stamp_ns: int, x: float, y: float
                ) -> tuple[WheelCommand, ControllerStatus] | None:
        """A position [m] of the pose source (ignored without guidance); the pending tick's
        (command, status) if this was the pose it waited for."""
        if self.guidance is None or not self.guidance.on_pose(stamp_ns, x, y):
            return None
        if self.pending is not None and self.guidance.ready(self.pending[0].stamp_ns):
            return self.complete()
        return None

    def on_wheels(self, state: WheelState) -> bool:
        """A wheel state (the plant's or the bridge's): the measured rim speeds the laws that
        measure use (a law that does not ignores it); False (counted) if refused
        (:class:`WheelSpeeds`)."""
        return self.policy is None or self.wheels.on_state(state)

    def measured(self, imu: Imu) -> Measured:
        """What the tick of the IMU sample ``imu`` measured
        (:class:`~services.controller.laws.Measured`)."""
        ground, progress = self.pose_speed.speeds()
        return Measured(yaw_rate=imu.gyro.z, accel=(imu.accel.x, imu.accel.y, imu.accel.z),
                        rim=self.wheels.at(imu.stamp_ns), ground_speed=ground,
                        progress_speed=progress, dt=1.0 / self.config.rate_hz)

    def complete(self) -> tuple[WheelCommand, ControllerStatus] | None:
        """Decide the pending tick now, on the newest pose there is (None if none pends)."""
        if self.pending is None:
            return None
        imu, psi = self.pending
        self.pending = None
        return self._decide(imu, psi)

    def _decide(self, imu: Imu, psi: float) -> tuple[WheelCommand, ControllerStatus]:
        cfg = self.config
        stamp_ns = imu.stamp_ns
        fault = ""
        if self.guidance is None:
            psi_ref = cfg.psi_ref
            theta = psi - psi_ref  # equation 2
        else:  # the heading from where the rover was placed; the reference from the path
            psi = self.guidance.start_yaw + psi
            ref = self.guidance.reference(stamp_ns)
            theta = wrap(psi - ref.psi_ref)  # equation 2, the shorter way round
            psi_ref = psi - theta
            fault = "pose_stale" if ref.stale else ""
            self.last_reference = ref
            self.pose_speed.on_reference(ref)
        theta_prime = deadband(theta, cfg.theta_db)  # equation 3
        u = cfg.kp * theta_prime  # equation 4
        if self.policy is None:
            v_left, v_right = self.law.sides(u, self.limits)  # equation 5 (or a baseline)
        else:
            v_left, v_right = self.policy.sides(u, self.measured(imu))
        floor = min(cfg.v_min, cfg.v_ref)
        if not (math.isfinite(v_left) and math.isfinite(v_right)):  # never a NaN on a wheel
            v_left = v_right = floor
            fault = "law_nonfinite"
        command = WheelCommand(
            stamp_ns=stamp_ns, seq=self.tick, mode=self.mode, imu_stamp_ns=stamp_ns,
            tick=self.tick, v=self.rover.side_speeds(v_left, v_right))
        status = ControllerStatus(
            stamp_ns=stamp_ns, seq=self.tick, mode=self.mode, imu_stamp_ns=stamp_ns,
            psi=psi, psi_ref=psi_ref, theta=theta, theta_prime=theta_prime, u=u,
            v_left=v_left, v_right=v_right,
            at_floor_left=v_left <= floor and theta_prime != 0.0,
            at_floor_right=v_right <= floor and theta_prime != 0.0,
            at_ceiling=theta_prime != 0.0 and max(v_left, v_right) >= self.limits.top_speed,
            fault=fault, samples=self.samples, rejected=self.rejected)
        self.tick += 1
        self.last_status = status
        return command, status

    def stop(self, fault: str) -> tuple[WheelCommand, ControllerStatus]:
        """The command that stops every wheel (mode STOP, after the IMU went stale), with
        its status."""
        stamp = self.heading.last_stamp_ns or 0
        self.heading.after_stall()  # the gap is judged on the IMU's own stamps, not wall time
        command = WheelCommand(stamp_ns=stamp, seq=self.tick, mode=STOP, imu_stamp_ns=stamp,
                               tick=self.tick, v=[0.0] * self.rover.count)
        status = ControllerStatus(
            stamp_ns=stamp, seq=self.tick, mode=STOP, imu_stamp_ns=stamp,
            psi=self.heading.psi, psi_ref=self.config.psi_ref,
            theta=self.heading.psi - self.config.psi_ref, theta_prime=0.0,
            u=0.0, v_left=0.0, v_right=0.0, at_floor_left=False, at_floor_right=False,
            at_ceiling=False, fault=fault, samples=self.samples, rejected=self.rejected)
        self.tick += 1
        return command, status


MIN_POLL_S = 0.001  # chosen: a poll lands this long past its due time, never just before it [s]


class Tick(NamedTuple):
    """What one event of :class:`WatchedController` asks the shell to do: publish
    ``output`` (command, status) if any, and raise (``fault`` True) or clear (False) the
    ``imu_stale`` fault if ``fault`` is not None."""

    output: tuple[WheelCommand, ControllerStatus] | None
    fault: bool | None


class WatchedController:
    """A :class:`HeadingController` with its IMU watchdog (services.watchdog.Watchdog).

    Pure: the wall clock is injected (time.monotonic in the service, a fake in tests). The
    watchdog is fed by every sample that advances the IMU clock (a repeated stamp, a frozen
    IMU, does not feed it) and armed by the first. The shell calls :meth:`on_imu` for each
    sample and :meth:`poll` on a timer: while ``imu_timeout_s`` [s] of the clock pass
    without a new sample, every poll commands zero speed on every wheel (mode STOP). At the
    end of a simulated run (:meth:`stand_down`) the IMU stream ends by design: the watchdog is
    disarmed until the next run.
    """

    FAULT = "imu_stale"

    def __init__(self, config: ControllerConfig, rover: Rover,
                 clock: Callable[[], float] = time.monotonic, guidance: Guidance | None = None):
        self.core = HeadingController(config, rover, guidance)
        self.watchdog = Watchdog(config.imu_timeout_s, clock)
        self.clock = clock
        self._pending_since: float | None = None  # wall time a tick started waiting for its pose
        self.stood_down = False

    def stand_down(self, down: bool = True) -> None:
        """``down``: the run has ended (the simulated plant's token is gone), so the end of
        the IMU stream is no fault: the watchdog is disarmed and polls do nothing. ``down``
        False: a new run; its first sample arms the watchdog."""
        self.stood_down = down
        self.watchdog.disarm()

    @property
    def stale(self) -> bool:
        return self.watchdog.expired

    def on_imu(self, imu: Imu) -> Tick:
        """One sample: the tick's output if any; fault False when it ends a stale spell.
        Raises Rejected (the sample is not used and does not feed the watchdog)."""
        samples = self.core.samples
        pending = self.core.pending
        output = self.core.on_imu(imu)
        if self.core.samples == samples:  # a repeated stamp carries no news
            return Tick(None, None)
        if self.core.pending is not None and self.core.pending is not pending:
            self._pending_since = self.clock()
        return Tick(output, False if self.watchdog.feed() else None)

    def on_pose(self, stamp_ns: int, x: float, y: float) -> Tick:
        """A position of the pose source: the output of the tick that waited for it, if any."""
        return Tick(self.core.on_pose(stamp_ns, x, y), None)

    def next_poll_s(self, period_s: float) -> float:
        """Seconds until :meth:`poll` has something to do: a control period ``period_s``
        while stale (a stop command each); else the moment the watchdog would trip or a tick
        waiting for its pose would be decided, whichever is first (at most ``period_s``
        before the first sample). Polled so, the shell wakes about once per
        ``imu_timeout_s`` while samples flow instead of twice a control period."""
        age = self.watchdog.age()
        if self.stale:
            return period_s
        if age is None:
            return self.watchdog.timeout_s
        due = self.watchdog.timeout_s - age
        if self.core.pending is not None and self._pending_since is not None:
            waited = self.clock() - self._pending_since
            due = min(due, self.core.guidance.config.pose_wait_s - waited)
        return max(due, 0.0) + MIN_POLL_S

    def poll(self) -> Tick:
        """The watchdog: while stale, a stop command; fault True when it trips. A tick that
        waited ``[guidance] pose_wait_s`` for its pose is decided on the newest there is."""
        if self.stood_down:
            return Tick(None, None)
        tripped = self.watchdog.check()
        if not self.watchdog.expired:
            guidance = self.core.guidance
            if (self.core.pending is not None and self._pending_since is not None
                    and self.clock() - self._pending_since >= guidance.config.pose_wait_s):
                return Tick(self.core.complete(), None)
            return Tick(None, None)
        self.core.pending = None
        return Tick(self.core.stop(self.FAULT), True if tripped else None)
