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

__all__ = ["TruthViews", "PATH_EVERY_NS", "PATH_PUBLISH_NS", "PATH_MAX_POSES"]

PATH_EVERY_NS = 100_000_000  # a pose of the path every 0.1 s of the truth's clock
PATH_PUBLISH_NS = 1_000_000_000  # the path is written every 1 s of it
PATH_MAX_POSES = 2000  # then every other pose is dropped (a long run keeps its whole shape)


class TruthViews:
    """The derived views of one run's truth stream (it keeps the path driven so far)."""

    def __init__(self):
        self._path: list[tuple[float, float, float]] = []
        self._path_next_ns: int | None = None
        self._path_publish_ns: int | None = None

    def of(self, truth) -> list[tuple[str, str, bytes, int]]:
        """``(name, schema, JSON, sequence)`` of the views due for this truth: its
        FrameTransform and, when due, the path."""
        stamp = truth.stamp_ns
        sec, nsec = divmod(stamp, 1_000_000_000)
        x, y, yaw = truth.pose.x, truth.pose.y, truth.pose.yaw
        # %r of a float is its repr: the shortest text that reads back as the same float
        tf = (b'{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"world","child_frame_id":"base_link",'
              b'"translation":{"x":%r,"y":%r,"z":0.0},"rotation":{"x":0.0,"y":0.0,"z":%r,"w":%r}}'
              % (sec, nsec, x, y, math.sin(yaw / 2), math.cos(yaw / 2)))
        views = [("tf", "foxglove.FrameTransform", tf, truth.seq & 0xFFFFFFFF)]
        if self._path_next_ns is None or stamp >= self._path_next_ns:
            self._path.append((x, y, yaw))
            self._path_next_ns = stamp + PATH_EVERY_NS
            if len(self._path) > PATH_MAX_POSES:
                self._path = self._path[::2]
        if self._path_publish_ns is None or stamp >= self._path_publish_ns or truth.done:
            self._path_publish_ns = stamp + PATH_PUBLISH_NS
            poses = b",".join(b'{"position":{"x":%r,"y":%r,"z":0.0},"orientation":{"x":0.0,"y":0.0,"z":%r,"w":%r}}'
                              % (px, py, math.sin(pyaw / 2), math.cos(pyaw / 2))
                              for px, py, pyaw in self._path)
            path = b'{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"world","poses":[%s]}' % (sec, nsec, poses)
            views.append(("path", "foxglove.PosesInFrame", path, 0))
        return views
