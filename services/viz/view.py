"""Messages of the bus -> Rerun: the picture of a run, shared by `rover viz` and `rover replay --rrd`.

Everything is logged on the ``sim_time`` timeline (the messages' ``stamp_ns``, as a duration).
Entities (SI units in the 3D scene; the plots in the units of `rover up`'s summary):

- ``world/ground``, ``world/grid`` (static): the ground, with a line every metre: sized to the
  scenario's path and tilted as its height map (services.viz.terrain), or without a scenario a
  flat strip extended as the rover drives; ``world/reference`` (static): the line Y = 0,
  labelled at its start (a scenario with a path: ``world/terrain/path`` instead);
- ``world/trajectory``: the path of the rover (from Truth), in segments of ``SEGMENT_POINTS``
  points: closed segments ``world/trajectory/s<k>`` are logged once, the open one
  ``world/trajectory/open`` is re-logged as it grows, so any time shows the path so far;
- ``world/rover`` (Transform3D: position on the ground, heading, the ground's tilt) with, drawn
  from the rover file (services.rover.Rover): ``world/rover/body`` (static: a translucent chassis
  box), ``world/rover/wheels`` (one cylinder per ``[[wheel]]``, sunk to its sinkage, coloured by
  slip, services.viz.panel.slip_color), ``world/rover/grousers`` (turning with the wheel's omega);
- ``world/rover/camera`` (static): the camera the follow view looks through (``follow_eye``);
  ``world/overview`` (static): the camera straight over the whole ground;
- ``panel/...``: the wheels at the time cursor as bars at one scale (services.viz.panel):
  ``panel/ft`` (Fx, Fz of the F/T sensors), ``panel/wheels`` (sinkage, slip; Truth), static axes;
- time series, every point drawn (no aggregation over a pixel; the control step's signals as
  steps, held until the next tick): ``plots/heading`` (θ, θ′, ±θ_db [deg]), ``plots/psi`` (ψ,
  ψ_ref [deg]), ``plots/u`` [m/s] and ``plots/speed/command`` (v_ref, v_left, v_right [m/s]) and
  ``plots/flags/controller`` (lanes of the floor and ceiling flags and of the controller's fault)
  from ControllerStatus; ``plots/speed/rover`` (the rover's forward speed, Truth);
  ``plots/lateral/y`` [m] (Truth); one series per wheel: ``plots/cmd/command`` (WheelCommand) and
  ``plots/cmd/measured`` (WheelState's rim speed) [m/s], ``plots/fx``, ``plots/fy``, ``plots/fz``
  [N] (the F/T sensors), ``plots/slip`` [-], ``plots/slip_angle`` [deg], ``plots/sinkage`` [mm]
  (Truth); ``plots/flags/faults`` (a point per Fault on the bus) and ``faults`` (its text).

The heading plot's θ is the controller's, against its reference ψ_ref: on a path, the
guidance's ψ_ref(t); the summary of `rover up` reports the error against the fixed psi_ref of
the controller file, so on a curved path the two differ by the path's turn (``HEADING_NOTE``).

Each wheel has one colour in every plot and on its grousers (``wheel_colors``): left wheels
cool, right wheels warm, front to rear; front wheels' lines are drawn wider.

A per-wheel message that does not fit the rover (a Truth, WheelCommand or WheelState with
another wheel count, a Wrench of a wheel the rover does not have) is not drawn: it is counted
in ``rejected`` (codes ``wheel_count``, ``unknown_wheel``) and passed to ``on_reject``.

``max_rate_hz`` decimates per stream (type, and wheel for F/T) on the stamps, whatever the
machine's load (``Decimator``): a message closer than 1/max_rate_hz to the last one drawn of its
stream is skipped (0 draws everything); `rover viz` decimates before its queue with its own.
``calls`` counts the Rerun log calls made; the entities that
change every control tick are ``TICK_ENTITIES`` (whatever the rover: the viewer's cost grows
with the chunks it is sent, one per entity per flush).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Callable

import msgspec
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from schemas.messages import ControllerStatus, Fault, Truth, WheelCommand, WheelState, Wrench
from services.rover import Rover
from services.sensors.config import FtConfig, default_ft, ft_mount
from services.sensors.models import body_force
from services.viz import panel
from services.viz.panel import slip_color
from services.viz.terrain import Ground, TerrainLayer

__all__ = ["TIMELINE", "RerunView", "blueprint", "BODY_HEIGHT", "SEGMENT_POINTS", "LINE_LIFT", "LINE_RADIUS",
           "SERIES", "PER_WHEEL", "STEPPED", "HEADING_NOTE", "follow_eye", "look_at", "wheel_colors",
           "wheel_widths", "slip_color", "body_box", "wheel_centers", "grouser_strips", "calls_per_tick",
           "TICK_ENTITIES", "FLAG_LANES", "overview_height", "Decimator", "heading_range",
           "HEADING_SPAN_DB"]

TIMELINE = "sim_time"
BODY_HEIGHT = 0.10  # [m]; chosen: drawn, not measured (the rover file gives no body height)
SEGMENT_POINTS = 100  # trajectory points per logged segment
LINE_LIFT = 0.002  # a line's centre is this far above its radius: it lies on the ground, not in it [m]
LINE_RADIUS = 0.012  # the reference's and the trajectory's radius in the follow view [m]
OVERVIEW_LINE_PX = 1.5  # ... and in the overview, in screen points (metres would be under a pixel)
GROUSER_LINE = 0.0025  # [m]
FT_SILENCE_NS = 250_000_000  # a wheel's F/T silent this long no longer holds the others back [ns]
# The camera of the view that follows the rover, in body lengths: it looks at a point a quarter
# of the length ahead of the centre from behind, to the left and above (about 30 deg down).
FOLLOW_TARGET = (0.24, 0.0, 0.06)
FOLLOW_OFFSET = (-2.0, 1.15, 1.45)
FOLLOW_FOV_DEG = 40.0
OVERVIEW_FOV_DEG = 20.0
OVERVIEW_ASPECT = 2.0  # the overview panel's width over its height (the blueprint's shares)
# Per-wheel colours, front to rear on each side: left cool, right warm (Tableau 10).
SIDE_COLORS = {"left": ((31, 119, 180), (44, 160, 44), (148, 103, 189), (23, 190, 207)),
               "right": ((255, 127, 14), (214, 39, 40), (140, 86, 75), (227, 119, 194))}
LINE_WIDTHS = (3.0, 1.75, 1.0, 0.75)  # [px] front to rear on each side
MEASURED_POINT = 1.5  # the measured rim speeds' marker size [px]
COLORS = {"reference": (40, 150, 60), "trajectory": (200, 30, 30), "body": (110, 110, 125, 90),
          "fz": (110, 110, 110), "sinkage": (140, 100, 50), "axis": (60, 60, 60), "tick": (160, 160, 160)}
NUMBERS = dict(radii=[0.01], colors=[(40, 40, 40)], show_labels=True)  # the panel's numbers
HEADING_NOTE = ("θ = ψ − ψ_ref(t), the guidance's reference on a path; the run's summary takes the "
                "controller file's fixed psi_ref, so on a curved path they differ by the path's turn")

# time-series view origin -> its title; per-wheel series are its children, named by wheel
SERIES = {
    "plots/heading": "heading error θ, θ′, ±θ_db [deg] (ψ_ref: guidance)",
    "plots/psi": "heading ψ and reference ψ_ref [deg]",
    "plots/u": "proportional input u [m/s]",
    "plots/speed": "rover speed (truth) against v_ref, side commands [m/s]",
    "plots/cmd": "rim speed: commanded (lines) and measured (dots) [m/s]",
    "plots/lateral": "lateral deviation y [m]",
    "plots/flags": "lanes ↓ fault · floor L · floor R · ceiling · ctrl fault",
    "plots/fx": "drawbar pull Fx, F/T sensors [N]",
    "plots/fy": "lateral force Fy, F/T sensors [N]",
    "plots/fz": "normal load Fz, F/T sensors [N]",
    "plots/slip": "slip ratio [-]",
    "plots/slip_angle": "slip angle [deg]",
    "plots/sinkage": "sinkage [mm]",
}
# plots without a legend: a single line, or the lanes (the title names them, top down)
UNLABELLED = ("plots/u", "plots/lateral", "plots/flags")
CONTROL_PLOTS = ("plots/heading", "plots/psi", "plots/u", "plots/speed", "plots/cmd", "plots/lateral", "plots/flags")
WHEEL_PLOTS = ("plots/fx", "plots/fy", "plots/fz", "plots/slip", "plots/slip_angle", "plots/sinkage")
PER_WHEEL = ("plots/cmd/command", "plots/fx", "plots/fy", "plots/fz", "plots/slip", "plots/slip_angle",
             "plots/sinkage")  # legends: the wheels
# Entities of the control step (held until the next tick): drawn as steps
STEPPED = ("plots/heading", "plots/psi", "plots/u", "plots/speed/command", "plots/cmd/command",
           "plots/flags/controller")
# The flags' lanes, bottom to top: a flag raises its lane's line by FLAG_HIGH while set
FLAG_LANES = ("controller fault", "ceiling", "floor R", "floor L")
FAULT_LANE = len(FLAG_LANES)
FLAG_HIGH = 0.7
LEGEND_CORNER = rrb.Corner2D.RightTop
# The heading plot's fixed y range: +-HEADING_SPAN_DB deadbands, so that the +-theta_db lines
# sit inside it with the signal around them (an automatic range put them on its edges), or the
# start's heading error with a deadband to spare, whichever is larger (chosen)
HEADING_SPAN_DB = 3.0
TIME_MARGIN_S = 2.0  # the plots' time axis ends this far past the cursor: the legend's room [s]


def _side_rank(rover: Rover) -> list[int]:
    """Each wheel's place on its side, front (0) to rear."""
    ranks = []
    for i, wheel in enumerate(rover.wheels):
        side = sorted(rover.indices(wheel.side), key=lambda j: (-rover.wheels[j].x, j))
        ranks.append(side.index(i))
    return ranks


def wheel_colors(rover: Rover) -> list[tuple[int, int, int]]:
    """One colour per wheel in bus order: left wheels cool, right warm, in a distinct colour
    each from front to rear (a side of more than four wheels repeats them)."""
    return [SIDE_COLORS[w.side][k % len(SIDE_COLORS[w.side])] for w, k in zip(rover.wheels, _side_rank(rover))]


def wheel_widths(rover: Rover) -> list[float]:
    """Line width of each wheel's series [px]: front wheels widest, so that a rear wheel's line
    over a front one's (the same command) leaves both visible."""
    return [LINE_WIDTHS[min(k, len(LINE_WIDTHS) - 1)] for k in _side_rank(rover)]


def body_box(rover: Rover) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Centre and half sizes [m] of the drawn chassis: between the wheels' inner faces, over
    ``[body] length`` less the largest wheel's diameter, ``BODY_HEIGHT`` high, centred at the
    centre-of-mass height (never below the ground)."""
    wheels, body = rover.wheels, rover.body
    half_width = max(min(abs(w.y) - w.width / 2 for w in wheels), 0.05)
    half_length = max(body.length / 2 - max(w.radius for w in wheels), 0.05)
    z = max(body.cg_height, BODY_HEIGHT / 2)
    return (0.0, 0.0, z), (half_length, half_width, BODY_HEIGHT / 2)


def wheel_centers(rover: Rover, sinkage=None) -> list[tuple[float, float, float]]:
    """Wheel centres in the body frame [m]: (x, y, radius - sinkage), the rim sunk to its
    sinkage below the ground's top (z = 0)."""
    sinkage = sinkage if sinkage is not None else [0.0] * rover.count
    return [(w.x, w.y, w.radius - z) for w, z in zip(rover.wheels, sinkage)]


def grouser_strips(rover: Rover, centers, phases) -> tuple[list[np.ndarray], list[tuple[int, int, int]]]:
    """One strip per grouser of every wheel (inner face, tip, tip, outer face: a plate across the
    tread, ``grouser_height`` high), at the wheel's phase [rad], and the strips' colours."""
    strips, colors = [], []
    for w, (cx, cy, cz), phase, color in zip(rover.wheels, centers, phases, wheel_colors(rover)):
        if w.grouser_count == 0 or w.grouser_height <= 0:
            continue
        a = phase + 2 * math.pi * np.arange(w.grouser_count) / w.grouser_count
        s, c = np.sin(a), np.cos(a)
        y0, y1 = cy - w.width / 2, cy + w.width / 2
        r0, r1 = w.radius, w.radius + w.grouser_height
        for sk, ck in zip(s, c):
            strips.append(np.array([(cx + r0 * sk, y0, cz + r0 * ck), (cx + r1 * sk, y0, cz + r1 * ck),
                                    (cx + r1 * sk, y1, cz + r1 * ck), (cx + r0 * sk, y1, cz + r0 * ck)]))
        colors += [color] * w.grouser_count
    return strips, colors


def follow_eye(rover: Rover) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Position and look target [m] of the follow camera in the body frame, scaled to the
    rover's ``[body] length``."""
    length = rover.body.length
    target = tuple(length * t for t in FOLLOW_TARGET)
    return tuple(t + length * o for t, o in zip(target, FOLLOW_OFFSET)), target


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """The rotation [right, down, forward] (columns) of a camera (Rerun's RDF) at ``position``
    looking at ``target`` with ``up`` upward on its image."""
    f = np.subtract(target, position).astype(float)
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    return np.column_stack([r, np.cross(f, r), f])


TICK_ENTITIES = ("world/rover", "world/trajectory/open", "world/rover/wheels", "world/rover/grousers",
                 "panel/wheels", "panel/wheel_numbers", "plots/lateral/y", "plots/slip", "plots/slip_angle",
                 "plots/sinkage",
                 "plots/speed/rover",  # Truth
                 "panel/ft", "panel/ft_numbers", "plots/fx", "plots/fy", "plots/fz",  # the F/T samples of all wheels
                 "plots/cmd/command", "plots/cmd/measured",  # WheelCommand, WheelState
                 "plots/heading", "plots/psi", "plots/u", "plots/speed/command",
                 "plots/flags/controller")  # ControllerStatus


def calls_per_tick(rover: Rover | None = None) -> int:
    """Rerun log calls when every stream is drawn once a control tick: one per entity of
    ``TICK_ENTITIES``, whatever the rover (and a closed trajectory segment every SEGMENT_POINTS)."""
    return len(TICK_ENTITIES)


def overview_height(extent, fov_deg: float = OVERVIEW_FOV_DEG, aspect: float = OVERVIEW_ASPECT) -> float:
    """How high over the ground's middle the overview camera sees all of ``extent`` [m]."""
    (x0, x1), (y0, y1) = extent
    half = max((y1 - y0) / 2, (x1 - x0) / 2 / aspect) * 1.05
    return half / math.tan(math.radians(fov_deg) / 2)


def heading_range(controller, scenario=None) -> tuple[float, float]:
    """The heading plot's y range [deg] for ``controller`` (its theta_db, psi_ref [rad]) on
    ``scenario``: +-HEADING_SPAN_DB deadbands, or wider to hold the start's heading error (against
    the path's heading, or without a path the controller's psi_ref) and a deadband more."""
    db = controller.theta_db
    error = 0.0
    if scenario is not None:
        path = scenario.path
        reference = math.radians(path.heading_deg) if path.given else controller.psi_ref
        error = math.remainder(scenario.start_yaw - reference, 2 * math.pi)
    half = math.degrees(max(HEADING_SPAN_DB * db, abs(error) + db))
    return -half, half


def blueprint(rover: Rover | None = None, heading: tuple[float, float] | None = None) -> rrb.Blueprint:
    """The layout the viewer opens on: left, a 3D view that follows the rover from behind, under
    it the wheels at the cursor (bars at one scale), the whole path from above and the faults;
    then a column of the controller's plots and one of the wheels' (legends at the top right, in
    the room the time axis leaves past the cursor); the time panel collapsed to its play bar,
    the other panels hidden. ``heading`` [deg]: the heading plot's fixed y range
    (``heading_range``; None: automatic)."""
    name = rover.name if rover is not None else "rover"
    position, target = follow_eye(rover) if rover is not None else ((-1.6, 0.9, 1.2), (0.2, 0.0, 0.05))
    time_axis = rrb.TimeAxis(view_range=rrb.TimeRange(
        start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative(seconds=TIME_MARGIN_S)))

    def plot(origin: str) -> rrb.TimeSeriesView:
        legend = rrb.PlotLegend(corner=LEGEND_CORNER, visible=origin not in UNLABELLED)
        axis_y = rrb.ScalarAxis(range=heading) if origin == "plots/heading" and heading is not None else None
        return rrb.TimeSeriesView(origin=origin, name=SERIES[origin], plot_legend=legend, axis_x=time_axis,
                                  axis_y=axis_y)

    follow = rrb.Spatial3DView(
        origin="world", name=f"{name}, followed · wheel colour = slip (colour bar below) · grid 1 m",
        line_grid=rrb.LineGrid3D(visible=False),
        contents=["+ world/**", "- world/overview", "- world/terrain/contour_labels"],
        defaults=[rr.LineStrips3D.from_fields(radii=[LINE_RADIUS])],
        overrides={"world/grid": rr.LineStrips3D.from_fields(radii=[rr.Radius.ui_points(1.0)])},
        eye_controls=rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, tracking_entity="world/rover/camera",
                                       eye_up=(0.0, 0.0, 1.0), position=position, look_target=target))
    columns = panel.columns(rover) if rover is not None else []
    rows = rover.count + 1 if rover is not None else 5
    wheel_share = 3 + max(rows - 5, 0) / 2  # a taller panel for more wheels: rows keep their height
    wheels = rrb.Spatial2DView(
        origin="panel", name="wheels at the time cursor, one scale per column (left side above, right below)",
        visual_bounds=rrb.VisualBounds2D(
            x_range=(-0.2, (columns[-1].x0 + panel.COLUMN_WIDTH + 0.6) if columns else 25.0),
            y_range=(-panel.TITLE_ABOVE - 0.6, rows + panel.TICKS_BELOW + panel.COLOUR_BAR_BELOW + 0.6)))
    whole = rrb.Spatial3DView(
        origin="world", name="the whole path from above (reference green, trajectory red; grid 1 m)",
        contents=["+ world/**", "- world/rover/wheels", "- world/rover/grousers", "- world/rover/camera"],
        line_grid=rrb.LineGrid3D(visible=False),
        defaults=[rr.LineStrips3D.from_fields(radii=[-OVERVIEW_LINE_PX])],
        eye_controls=rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, tracking_entity="world/overview",
                                       position=(0.0, 0.0, 10.0), look_target=(0.0, 0.0, 0.0),
                                       eye_up=(0.0, 1.0, 0.0)))
    faults = rrb.TextLogView(origin="faults", name="faults on the bus (service code: reason, count)")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(follow, wheels, whole, faults, row_shares=[5, wheel_share, 3, 1]),
            rrb.Vertical(*(plot(o) for o in CONTROL_PLOTS)),
            rrb.Vertical(*(plot(o) for o in WHEEL_PLOTS)),
            column_shares=[2, 1, 1],
        ),
        rrb.TimePanel(timeline=TIMELINE, state=rrb.PanelState.Collapsed),
        rrb.BlueprintPanel(state=rrb.PanelState.Hidden),
        rrb.SelectionPanel(state=rrb.PanelState.Hidden),
    )


def _lines(names, colors, widths=None, stepped: bool = False) -> rr.SeriesLines:
    """Series style: every point drawn (no averaging over a pixel); steps for the control step's."""
    return rr.SeriesLines(names=names, colors=colors, widths=widths, aggregation_policy="Off",
                          interpolation_mode="StepAfter" if stepped else "Linear")


class Decimator:
    """Keeps a message of a stream (its type, and wheel for F/T) at most every 1/max_rate_hz of
    its stamps (0: every one), whatever the machine's load; faults are always kept. ``skipped``
    counts the others. Each stream may be fed from its own thread."""

    def __init__(self, max_rate_hz: float = 0.0):
        self.min_period_ns = int(1e9 / max_rate_hz) if max_rate_hz > 0 else 0
        self.skipped = 0
        self._last: dict[tuple, int] = {}

    def keep(self, message: msgspec.Struct) -> bool:
        if not self.min_period_ns or isinstance(message, Fault):
            return True
        stream = (type(message), getattr(message, "wheel", None))
        last = self._last.get(stream)
        if last is not None and 0 <= message.stamp_ns - last < self.min_period_ns:
            self.skipped += 1
            return False
        self._last[stream] = message.stamp_ns
        return True


class RerunView:
    """Draws messages of ``rover`` into one Rerun recording; ``counts`` holds samples logged
    per entity, ``calls`` the Rerun log calls, ``rejected`` the messages that do not fit the
    rover, per code; ``on_reject`` (code, reason) hears of each one. ``controller`` (a
    ControllerConfig: v_ref, theta_db) defaults to the controller file's for the rover."""

    def __init__(self, recording: rr.RecordingStream, rover: Rover, max_rate_hz: float = 0.0,
                 on_reject: Callable[[str, str], None] | None = None, scenario=None,
                 ft: FtConfig | None = None, controller=None):
        self.rec = recording
        self.rover = rover
        if controller is None:
            from services.controller.node import config_for

            controller = config_for(rover=rover)
        self.controller = controller
        ft = ft or default_ft()  # the F/T sensors' mounting: Wrench -> the wheel's Fx, Fy, Fz
        self._mounts = [ft_mount(ft, w.side) for w in rover.wheels]
        self.decimator = Decimator(max_rate_hz)
        self.counts: dict[str, int] = {}
        self.calls = 0
        self.rejected: Counter[str] = Counter()
        self.faults = 0  # Fault messages drawn
        self.on_reject = on_reject
        self._index = {name: i for i, name in enumerate(rover.names)}
        self._segment: list[tuple[float, float, float]] = []
        self._segments = 0
        self._force = np.zeros((rover.count, 3))  # latest F/T sample per wheel, body axes [N]
        self._ft_stamp = [-1] * rover.count  # its stamp [ns]
        self._ft_drawn_at = -1  # stamp of the F/T samples last drawn [ns]
        self._phase = [0.0] * rover.count  # grouser angle of each wheel [rad]
        self._truth_at: int | None = None
        self._now_ns = 0  # the latest stamp drawn: where a Fault (wall-clock stamped) is drawn
        self._handlers = {Truth: self._truth, Wrench: self._wrench, WheelCommand: self._command,
                          WheelState: self._state, ControllerStatus: self._status}
        self._ground = TerrainLayer(scenario) if scenario is not None else Ground()
        self._columns = {c.key: c for c in panel.columns(rover)}
        self._rows = panel.row_y(rover)
        self._static()

    # -- public ----------------------------------------------------------------------------
    @property
    def skipped(self) -> int:
        """Messages decimated away."""
        return self.decimator.skipped

    def log(self, message: msgspec.Struct) -> bool:
        """Draw one message at its stamp; False if it was decimated or is not drawn."""
        if isinstance(message, Fault):
            self._fault(message)
            return True
        handler = self._handlers.get(type(message))
        if handler is None or not self._fits(message) or not self.decimator.keep(message):
            return False
        self._now_ns = max(self._now_ns, message.stamp_ns)
        self.rec.set_time(TIMELINE, duration=message.stamp_ns * 1e-9)
        handler(message)
        return True

    def _fits(self, m: msgspec.Struct) -> bool:
        """Whether a per-wheel message fits the rover (else it is counted and reported)."""
        rover = self.rover
        if isinstance(m, Wrench):
            if m.wheel in self._index:
                return True
            code, reason = "unknown_wheel", (f"Wrench of wheel {m.wheel!r}: rover {rover.name} "
                                             f"has {', '.join(rover.names)}")
        else:
            values = {Truth: "wheels", WheelCommand: "v", WheelState: "v_rim"}.get(type(m))
            values = getattr(m, values) if values else None
            if values is None or len(values) == rover.count:
                return True
            code, reason = "wheel_count", (f"{type(m).__name__} has {len(values)} wheels, rover "
                                           f"{rover.name} has {rover.count}")
        self.rejected[code] += 1
        if self.on_reject is not None:
            self.on_reject(code, reason)
        return False

    # -- drawing ---------------------------------------------------------------------------
    def _put(self, entity: str, archetype, static: bool = False) -> None:
        self.rec.log(entity, archetype, static=static)
        self.calls += 1
        if not static:
            self.counts[entity] = self.counts.get(entity, 0) + 1

    def _static(self) -> None:
        rover = self.rover
        names = list(rover.names)
        colors, widths = wheel_colors(rover), wheel_widths(rover)
        center, half = body_box(rover)
        position, target = follow_eye(rover)
        self._put("world/rover/camera", rr.Transform3D(translation=position, mat3x3=look_at(position, target)),
                  static=True)
        self._put("world/rover/camera", rr.Pinhole(fov_y=math.radians(FOLLOW_FOV_DEG), aspect_ratio=1.6,
                                                   image_plane_distance=1e-4, line_width=0.0, color=(0, 0, 0, 0)), static=True)
        self._put("world/rover/body", rr.Boxes3D(half_sizes=[half], centers=[center], colors=[COLORS["body"]],
                                                 fill_mode="solid", labels=[rover.name], show_labels=False),
                  static=True)
        self._wheel_parts = dict(  # the wheels' fixed parts, logged with each Truth (nothing before)
            radii=[w.radius for w in rover.wheels], lengths=[w.width for w in rover.wheels],
            rotation_axis_angles=[rr.RotationAxisAngle(axis=(1.0, 0.0, 0.0), degrees=90.0)] * rover.count,
            fill_mode="solid")
        self._put("world/rover/grousers", rr.LineStrips3D.from_fields(radii=[GROUSER_LINE]), static=True)
        for entity in PER_WHEEL:
            self._put(entity, _lines(names, colors, widths, stepped=entity in STEPPED), static=True)
        self._put("plots/cmd/measured", rr.SeriesPoints(names=[f"{n} measured" for n in names], colors=colors,
                                                        marker_sizes=[MEASURED_POINT] * rover.count), static=True)
        grey = (150, 150, 150)
        self._put("plots/heading", _lines(["θ", "θ′ (deadband)", "+θ_db", "−θ_db"],
                                          [(190, 60, 60), (40, 170, 170), (80, 80, 80), (80, 80, 80)],
                                          [2.0, 1.5, 1.5, 1.5],
                                          stepped=True), static=True)
        self._put("plots/psi", _lines(["ψ", "ψ_ref"], [(60, 60, 190), (40, 150, 60)], [2.0, 1.25], stepped=True),
                  static=True)
        self._put("plots/u", _lines(["u"], [(40, 150, 130)], stepped=True), static=True)
        self._put("plots/speed/rover", _lines(["rover vx (truth)"], [(30, 30, 30)], [2.0]), static=True)
        self._put("plots/speed/command", _lines(["v_ref", "v_left", "v_right"],
                                                [grey, SIDE_COLORS["left"][0], SIDE_COLORS["right"][0]],
                                                [1.0, 1.5, 1.5], stepped=True), static=True)
        self._put("plots/lateral/y", _lines(["y"], [(170, 60, 170)], [2.0]), static=True)
        lane_colors = {"floor L": SIDE_COLORS["left"][0], "floor R": SIDE_COLORS["right"][0],
                       "ceiling": (214, 39, 40), "controller fault": (140, 80, 160)}
        self._put("plots/flags/controller", _lines(list(reversed(FLAG_LANES)),  # top to bottom
                                                   [lane_colors[n] for n in reversed(FLAG_LANES)], stepped=True),
                  static=True)
        self._put("plots/flags/faults", rr.SeriesPoints(names=["fault on the bus"], colors=[(200, 30, 30)],
                                                        markers=["cross"], marker_sizes=[4.0]), static=True)
        self._panel_static()
        self._draw_ground()

    def _panel_static(self) -> None:
        """The panel's names, titles, axes, ticks and the slip colour bar."""
        rover, rows = self.rover, self._rows
        bottom = max(rows) + 0.7
        self._put("panel/names", rr.Points2D([(0.0, y) for y in rows], radii=[0.01], colors=wheel_colors(rover),
                                             labels=list(rover.names), show_labels=True), static=True)
        axes, ticks, tick_at, tick_labels, titles = [], [], [], [], []
        for c in self._columns.values():
            axes.append([(c.zero, -0.6), (c.zero, bottom)])
            for t in c.ticks:
                ticks.append([(c.x(t), -0.6), (c.x(t), bottom)])
                tick_at.append((c.x(t), bottom + panel.TICKS_BELOW))
                tick_labels.append(f"{t:g}")
            titles.append((c.x0 + panel.COLUMN_WIDTH / 2, -panel.TITLE_ABOVE))
        self._put("panel/ticks", rr.LineStrips2D(ticks, colors=[COLORS["tick"]], radii=[0.01], draw_order=1.0),
                  static=True)
        self._put("panel/axes", rr.LineStrips2D(axes, colors=[COLORS["axis"]], radii=[0.02], draw_order=3.0),
                  static=True)
        self._put("panel/tick_labels", rr.Points2D(tick_at, radii=[0.01], colors=[COLORS["axis"]],
                                                   labels=tick_labels, show_labels=True), static=True)
        self._put("panel/titles", rr.Points2D(titles, radii=[0.01], colors=[COLORS["axis"]],
                                              labels=[c.title for c in self._columns.values()], show_labels=True),
                  static=True)
        strips, colors = panel.colour_bar(self._columns["slip"], bottom + panel.TICKS_BELOW + panel.COLOUR_BAR_BELOW)
        self._put("panel/slip_colour_bar", rr.LineStrips2D(strips, colors=colors, radii=[0.2]), static=True)

    def _draw_ground(self) -> None:
        """The ground and grid over the ground's extent, its reference line, the overview camera."""
        ground = self._ground
        (x0, x1), (y0, y1) = ground.extent
        height = overview_height(ground.extent)
        self._put("world/overview", rr.Transform3D(translation=((x0 + x1) / 2, (y0 + y1) / 2, height),
                                                   mat3x3=np.diag([1.0, -1.0, -1.0])), static=True)
        self._put("world/overview", rr.Pinhole(fov_y=math.radians(OVERVIEW_FOV_DEG), aspect_ratio=OVERVIEW_ASPECT,
                                               image_plane_distance=1e-4, line_width=0.0, color=(0, 0, 0, 0)), static=True)
        z = LINE_RADIUS + LINE_LIFT
        if isinstance(ground, TerrainLayer):  # the scenario's ground, patches, contours and path (issue 16)
            ground.draw(self._put, z, LINE_RADIUS)
        else:
            ground.draw_surface(self._put)
        if ground.has_path:
            return  # the scenario's path is the reference (world/terrain/path)
        # two strips, so that the label stands at the start, not at the middle of the line
        self._put("world/reference", rr.LineStrips3D(
            [[(x0, 0.0, z), (x0 + 0.5, 0.0, z)], [(x0 + 0.5, 0.0, z), (x1, 0.0, z)]],
            colors=[COLORS["reference"]], labels=["reference Y = 0", ""]), static=True)

    def _truth(self, m: Truth) -> None:
        rover, ground = self.rover, self._ground
        x, y, yaw = m.pose.x, m.pose.y, m.pose.yaw
        translation, rotation = ground.pose(x, y, yaw)
        self._put("world/rover", rr.Transform3D(translation=translation, mat3x3=rotation))
        z = float(translation[2]) + LINE_RADIUS + 2 * LINE_LIFT  # over the reference where they meet
        self._segment.append((x, y, z))
        line = dict(colors=[COLORS["trajectory"]])
        self._put("world/trajectory/open", rr.LineStrips3D([self._segment], **line))
        if len(self._segment) >= SEGMENT_POINTS:  # close it; the next one starts where it ends
            self._put(f"world/trajectory/s{self._segments}", rr.LineStrips3D([self._segment], **line))
            self._segments += 1
            self._segment = [self._segment[-1]]
        if ground.reach(x):
            self._draw_ground()
        dt = (m.stamp_ns - self._truth_at) * 1e-9 if self._truth_at is not None else 0.0
        self._truth_at = m.stamp_ns
        if 0.0 < dt < 1.0:  # the grousers turn with the wheel (a gap: they stay where they were)
            self._phase = [(p + w.omega * dt) % (2 * math.pi) for p, w in zip(self._phase, m.wheels)]
        sinkage = [w.sinkage for w in m.wheels]
        slips = [w.slip for w in m.wheels]
        centers = wheel_centers(rover, sinkage)
        self._put("world/rover/wheels", rr.Cylinders3D.from_fields(
            centers=centers, colors=[slip_color(s) for s in slips], **self._wheel_parts))
        strips, colors = grouser_strips(rover, centers, self._phase)
        self._put("world/rover/grousers", rr.LineStrips3D.from_fields(strips=strips, colors=colors))
        rows, sink, slip = self._rows, self._columns["sinkage"], self._columns["slip"]
        self._put("panel/wheels", rr.LineStrips2D(
            [panel.bar(sink, r, z * 1e3) for r, z in zip(rows, sinkage)]
            + [panel.bar(slip, r, s) for r, s in zip(rows, slips)],
            colors=[COLORS["sinkage"]] * rover.count + [slip_color(s) for s in slips], radii=[panel.BAR_HALF],
            draw_order=2.0))
        self._put("panel/wheel_numbers", rr.Points2D(
            [panel.number_at(sink, r) for r in rows] + [panel.number_at(slip, r) for r in rows],
            labels=[f"{z * 1e3:.1f} mm" + (" ENTRAPPED" if w.entrapped else "") for z, w in zip(sinkage, m.wheels)]
            + [f"{s:+.3f}" for s in slips], **NUMBERS))
        self._put("plots/lateral/y", rr.Scalars(ground.lateral(x, y)))  # against the path, if any
        self._put("plots/slip", rr.Scalars(slips))
        self._put("plots/slip_angle", rr.Scalars([math.degrees(w.slip_angle) for w in m.wheels]))
        self._put("plots/sinkage", rr.Scalars([z * 1e3 for z in sinkage]))
        self._put("plots/speed/rover", rr.Scalars(m.twist.vx))

    def _wrench(self, m: Wrench) -> None:
        i = self._index[m.wheel]
        self._force[i] = body_force(self._mounts[i], m)  # sensor axes -> body axes
        self._ft_stamp[i] = m.stamp_ns
        # One picture per sample time: the wheels' forces (plots and bars) are drawn together
        # once every wheel has reported since they were last drawn; a wheel silent for more than
        # FT_SILENCE_NS is not waited for (the others go on; its series has a gap, NaN).
        drawn_at = self._ft_drawn_at
        awaited = [t for t in self._ft_stamp if m.stamp_ns - t <= FT_SILENCE_NS]
        if not all(t > drawn_at for t in awaited):
            return
        fresh = np.array([t > drawn_at for t in self._ft_stamp])
        self._ft_drawn_at = m.stamp_ns
        shown = np.where(fresh[:, None], self._force, np.nan)
        for k, entity in enumerate(("plots/fx", "plots/fy", "plots/fz")):
            self._put(entity, rr.Scalars(shown[:, k]))
        rows, cx, cz, n = self._rows, self._columns["fx"], self._columns["fz"], self.rover.count
        fx, fz = self._force[:, 0], self._force[:, 2]
        self._put("panel/ft", rr.LineStrips2D(
            [panel.bar(cx, r, f) for r, f in zip(rows, fx)] + [panel.bar(cz, r, f) for r, f in zip(rows, fz)],
            colors=wheel_colors(self.rover) + [COLORS["fz"]] * n, radii=[panel.BAR_HALF], draw_order=2.0))
        self._put("panel/ft_numbers", rr.Points2D(
            [panel.number_at(cx, r) for r in rows] + [panel.number_at(cz, r) for r in rows],
            labels=[f"{f:+.1f} N" for f in fx] + [f"{f:.0f} N" for f in fz], **NUMBERS))

    def _command(self, m: WheelCommand) -> None:
        self._put("plots/cmd/command", rr.Scalars(m.v))

    def _state(self, m: WheelState) -> None:
        self._put("plots/cmd/measured", rr.Scalars(m.v_rim))

    def _status(self, m: ControllerStatus) -> None:
        db = math.degrees(self.controller.theta_db)
        self._put("plots/heading", rr.Scalars([math.degrees(m.theta), math.degrees(m.theta_prime), db, -db]))
        self._put("plots/psi", rr.Scalars([math.degrees(m.psi), math.degrees(m.psi_ref)]))
        self._put("plots/u", rr.Scalars(m.u))
        self._put("plots/speed/command", rr.Scalars([self.controller.v_ref, m.v_left, m.v_right]))
        flags = (bool(m.fault), m.at_ceiling, m.at_floor_right, m.at_floor_left)  # FLAG_LANES' order
        self._put("plots/flags/controller", rr.Scalars([k + FLAG_HIGH * f for k, f in enumerate(flags)][::-1]))

    def _fault(self, m: Fault) -> None:
        """A fault on the bus, at the latest sim time drawn (faults are stamped on the wall clock)."""
        self.faults += 1
        self.rec.set_time(TIMELINE, duration=self._now_ns * 1e-9)
        state = "" if m.active else " (cleared)"
        self._put("plots/flags/faults", rr.Scalars(FAULT_LANE + FLAG_HIGH / 2))
        self._put("faults", rr.TextLog(f"{m.service} {m.code}{state}: {m.reason} (count {m.count})",
                                       level="WARN" if m.active else "INFO"))
