"""The wheels at the time cursor, as bars at one scale per quantity (the ``panel`` 2D view).

A 3D view in perspective draws a near arrow larger than the same force far away, so left and
right cannot be compared there; this panel is orthographic: one row per wheel (left side front
to rear, then the right side), one column per quantity, each with its own fixed axis, ticks
and numbers:

- ``Fx`` drawbar pull [N] of the F/T sensors, from zero (right = pulling), in the wheel's colour;
- ``Fz`` normal load [N] of the F/T sensors, from zero;
- ``sinkage`` [mm] (Truth), from zero: 0 to ``SINKAGE_RANGE_MM``, so the paper's 10-25 mm read;
- ``slip`` [-] (Truth), from zero, coloured as the 3D wheels (``slip_color``), with a colour bar.

Fx's and Fz's ranges follow the rover's static load per wheel (``ranges``), so that any rover's
forces fill their columns. Pure geometry: services.viz.view logs it (entities ``panel/...``).
Panel units: a row is 1 high; x grows to the right, y down (Rerun's 2D views). The column titles
stand ``TITLE_ABOVE`` over the first row, the tick numbers ``TICKS_BELOW`` under the last and the
slip colour bar ``COLOUR_BAR_BELOW`` under it, so that no label covers a bar (a label is about
20 px high, a row 23-30 px on a 1080 px page).
"""

from __future__ import annotations

import math

import numpy as np

from services.rover import Rover

__all__ = ["SLIP_RANGE", "SINKAGE_RANGE_MM", "Column", "columns", "ranges", "row_order", "row_y", "bar", "number_at",
           "slip_color", "colour_bar", "nice", "NAME_WIDTH", "COLUMN_WIDTH", "BAR_HALF", "TITLE_ABOVE", "TICKS_BELOW",
           "COLOUR_BAR_BELOW"]

SLIP_RANGE = 0.2  # chosen: EX1's slips in the paper's runs lie within about +-0.15 [-]
SINKAGE_RANGE_MM = 30.0  # chosen: the runs' sinkage is 10-25 mm [mm]
GRAVITY = 9.81  # [m/s^2] the load scale only (the plant's soil gives the physics' gravity)
NAME_WIDTH = 1.4  # the wheel names' column [panel units]
COLUMN_WIDTH = 4.0
COLUMN_GAP = 3.2  # room for the numbers, right of each column, clear of a full bar's round end
SIDE_GAP = 0.5  # between the left and right rows
BAR_HALF = 0.3  # half a bar's thickness
TITLE_ABOVE = 1.5  # the column titles over the first row's centre
TICKS_BELOW = 0.45  # the tick numbers under the last row's bottom edge (its centre + 0.7)
COLOUR_BAR_BELOW = 1.5  # the slip colour bar under the tick numbers' row


class Column:
    """One quantity's column: its title, axis range (lo, hi) and ticks, where it starts (x0)."""

    def __init__(self, key: str, title: str, lo: float, hi: float, ticks: list[float], x0: float, unit: str):
        self.key, self.title, self.lo, self.hi, self.ticks, self.x0, self.unit = key, title, lo, hi, ticks, x0, unit

    def x(self, value: float) -> float:
        """Where ``value`` falls on the column (clipped to its range)."""
        f = (min(max(value, self.lo), self.hi) - self.lo) / (self.hi - self.lo)
        return self.x0 + f * COLUMN_WIDTH

    @property
    def zero(self) -> float:
        return self.x(0.0)


def nice(value: float) -> float:
    """The smallest 1, 2 or 5 times a power of ten at or above ``value`` (> 0)."""
    k = 10 ** math.floor(math.log10(value))
    return next(m * k for m in (1, 2, 5, 10) if m * k >= value - 1e-12)


def ranges(rover: Rover) -> tuple[float, float]:
    """(Fx range, Fz range) [N] of the rover: Fz up to 1.5 times its static load per wheel, Fx
    to +-0.3 of it (the drawbar pull of loose sand stays within), rounded up to 1-2-5."""
    load = rover.body.mass * GRAVITY / rover.count
    return nice(0.3 * load), nice(1.5 * load)


def _ticks(lo: float, hi: float, step: float) -> list[float]:
    return [round(v, 6) for v in np.arange(math.ceil(lo / step) * step, hi + step / 2, step)]


def columns(rover: Rover) -> list[Column]:
    fx, fz = ranges(rover)
    # three ticks a force column (the ends and zero, or the middle): their numbers stay apart
    specs = [("fx", "Fx [N] (+ pulls)", -fx, fx, fx, "N"), ("fz", "Fz [N]", 0.0, fz, fz / 2, "N"),
             ("sinkage", "sinkage [mm]", 0.0, SINKAGE_RANGE_MM, 10.0, "mm"),
             ("slip", "slip [-]", -SLIP_RANGE, SLIP_RANGE, SLIP_RANGE, "")]
    return [Column(key, title, lo, hi, _ticks(lo, hi, step), NAME_WIDTH + k * (COLUMN_WIDTH + COLUMN_GAP), unit)
            for k, (key, title, lo, hi, step, unit) in enumerate(specs)]


def row_order(rover: Rover) -> list[int]:
    """Wheel indices top to bottom: the left side front to rear, then the right side."""
    return [i for side in ("left", "right")
            for i in sorted(rover.indices(side), key=lambda j: (-rover.wheels[j].x, j))]


def row_y(rover: Rover) -> list[float]:
    """Each wheel's row centre (in bus order) [panel units]."""
    out = [0.0] * rover.count
    for row, i in enumerate(row_order(rover)):
        out[i] = row + (SIDE_GAP if rover.wheels[i].side == "right" else 0.0)
    return out


def number_at(column: Column, y: float) -> tuple[float, float]:
    """Where a row's number stands: in the gap right of the column."""
    return column.x0 + COLUMN_WIDTH + COLUMN_GAP / 2, y


def bar(column: Column, y: float, value: float) -> np.ndarray:
    """A bar from the column's zero to ``value`` on row ``y`` (a line strip of two points)."""
    return np.array([(column.zero, y), (column.x(value), y)])


def slip_color(slip: float) -> tuple[int, int, int]:
    """A wheel's colour for its slip: light grey at 0, to blue at -SLIP_RANGE (skidding: the
    ground faster than the rim) and red at +SLIP_RANGE and beyond (spinning)."""
    f = max(-1.0, min(1.0, slip / SLIP_RANGE))
    grey, end = (225, 225, 225), ((200, 30, 30) if f > 0 else (30, 90, 200))
    return tuple(round(g + abs(f) ** 0.75 * (e - g)) for g, e in zip(grey, end))


def colour_bar(column: Column, y: float, steps: int = 20) -> tuple[list[np.ndarray], list[tuple[int, int, int]]]:
    """The slip colour bar under the slip column: ``steps`` segments from -SLIP_RANGE to
    +SLIP_RANGE at row ``y``, each in its slip's colour."""
    edges = np.linspace(column.lo, column.hi, steps + 1)
    strips = [np.array([(column.x(a), y), (column.x(b), y)]) for a, b in zip(edges[:-1], edges[1:])]
    return strips, [slip_color((a + b) / 2) for a, b in zip(edges[:-1], edges[1:])]
