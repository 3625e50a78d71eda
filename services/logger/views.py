"""Foxglove's well-known views of the truth, as JSON: what the log (services/logger/mcaplog.py)
and the live connection (`rover foxglove`) both derive from each Truth message.

- ``tf``: the rover's pose as ``foxglove.FrameTransform`` (``world`` -> ``base_link``, REP-103/105);
- ``path``: every second of the truth's clock (and on the last truth), the path driven so far
  as ``foxglove.PosesInFrame`` in ``world`` (a pose every 0.1 s, at most 2000: then every
  other one is dropped, so a long run keeps its whole shape).

Both go on ``rover/<id>/foxglove/<name>`` with the schemas of
:data:`schemas.jsonschema.FOXGLOVE_SCHEMAS`.
"""

from __future__ import annotations

import math

import msgspec

__all__ = ["TruthViews", "PATH_EVERY_NS", "PATH_PUBLISH_NS", "PATH_MAX_POSES"]

PATH_EVERY_NS = 100_000_000  # a pose of the path every 0.1 s of the truth's clock
PATH_PUBLISH_NS = 1_000_000_000  # the path is written every 1 s of it
PATH_MAX_POSES = 2000  # then every other pose is dropped (a long run keeps its whole shape)


class _Time(msgspec.Struct):
    sec: int
    nsec: int


class _Vector3(msgspec.Struct):
    x: float
    y: float
    z: float


class _Quaternion(msgspec.Struct):
    x: float
    y: float
    z: float
    w: float


class _FrameTransform(msgspec.Struct):
    timestamp: _Time
    parent_frame_id: str
    child_frame_id: str
    translation: _Vector3
    rotation: _Quaternion


class _Pose(msgspec.Struct):
    position: _Vector3
    orientation: _Quaternion


class _PosesInFrame(msgspec.Struct):
    timestamp: _Time
    frame_id: str
    poses: list[_Pose]


def _yawed(yaw: float) -> _Quaternion:
    """The rotation of ``yaw`` [rad] about z."""
    return _Quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class TruthViews:
    """The derived views of one run's truth stream (it keeps the path driven so far)."""

    def __init__(self):
        self._path: list[_Pose] = []
        self._path_next_ns: int | None = None
        self._path_publish_ns: int | None = None
        # msgspec writes each float as the shortest text that reads back as the same float
        # (as repr), several times faster than formatting it in Python
        self._json = msgspec.json.Encoder()

    def of(self, truth) -> list[tuple[str, str, bytes, int]]:
        """``(name, schema, JSON, sequence)`` of the views due for this truth: its
        FrameTransform and, when due, the path."""
        stamp = truth.stamp_ns
        pose = truth.pose
        time = _Time(*divmod(stamp, 1_000_000_000))
        position, orientation = _Vector3(pose.x, pose.y, 0.0), _yawed(pose.yaw)
        tf = self._json.encode(_FrameTransform(time, "world", "base_link", position, orientation))
        views = [("tf", "foxglove.FrameTransform", tf, truth.seq & 0xFFFFFFFF)]
        if self._path_next_ns is None or stamp >= self._path_next_ns:
            self._path.append(_Pose(position, orientation))
            self._path_next_ns = stamp + PATH_EVERY_NS
            if len(self._path) > PATH_MAX_POSES:
                self._path = self._path[::2]
        if self._path_publish_ns is None or stamp >= self._path_publish_ns or truth.done:
            self._path_publish_ns = stamp + PATH_PUBLISH_NS
            path = self._json.encode(_PosesInFrame(time, "world", self._path))
            views.append(("path", "foxglove.PosesInFrame", path, 0))
        return views
