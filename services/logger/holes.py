"""Holes in a log: messages a publisher sent that never reached the logger (no zenoh here).

Every message of the stack carries ``seq``, its publisher's counter (schemas/messages.py),
so a reader that sees ``seq`` jump from n to n + k + 1 on a key knows that k messages were
lost on the way (a link outage, a drop under congestion, a session whose lease expired).
:class:`Holes` keeps, per key and publisher, the next ``seq`` it expects, and:

- counts each jump forward as a hole of ``seq - expected`` messages (``totals`` per key);
- treats a ``seq`` going backwards as a new publisher (a restarted service: it counts from 0
  again) and not as a hole; what that publisher sent before it stopped is not knowable;
- knows whether the link to the router is up (:meth:`Holes.link`: the router's liveliness
  token): while it is down every message sent is being lost, before any jump can say how
  many (a silent key alone proves nothing: its publisher may have stopped);
- reports, at each :meth:`Holes.tick`, one :class:`HoleReport`: active while the link is
  down or messages went missing since the last tick, then once inactive (so a storm of
  small holes is one report per tick, not one per hole).

Keys are told apart by publisher where the message names it (a ``Fault``'s ``service``);
the stack's access rules give every other key one publisher (docs/security.md). Reports are
returned for the caller to send (``rover logger``: ``log_hole`` faults); time is injected.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

__all__ = ["Holes", "HoleReport", "HOLE_CODE"]

HOLE_CODE = "log_hole"  # the fault code of a hole


@dataclass(frozen=True)
class HoleReport:
    """What to report after a tick: ``active`` messages are being lost (the link is down, or
    some went missing since the last tick), False they no longer are; ``key`` the one key
    concerned ('' for several, or the link); ``total`` messages lost on every key so far."""

    active: bool
    key: str
    total: int
    reason: str


@dataclass
class _Stream:
    next_seq: int


class Holes:
    """Sequence gaps per key and publisher; thread-safe (the subscription thread calls
    :meth:`on_message`, a timer :meth:`tick`)."""

    def __init__(self):
        self.totals: dict[str, int] = {}  # key -> messages lost
        self.holes: dict[str, int] = {}  # key -> holes found
        self.restarts: dict[str, int] = {}  # key -> publishers that started again from a lower seq
        self._streams: dict[tuple[str, str], _Stream] = {}
        self._new: dict[str, int] = {}  # key -> lost since the last tick
        self._down_since_s: float | None = None  # the link to the router is down since
        self._down_reported = False
        self._reported_active = False
        self._lock = threading.Lock()

    @property
    def lost(self) -> int:
        """Messages lost on every key so far."""
        return sum(self.totals.values())

    def on_message(self, key: str, seq: int, now_s: float, publisher: str = "") -> int:
        """A message ``seq`` on ``key`` arrived at ``now_s`` [s]: how many messages before it
        were lost (0: none; the hole is reported at the next :meth:`tick`)."""
        with self._lock:
            return self._seen(key, seq, publisher)

    def on_messages(self, messages, now_s: float) -> None:
        """:meth:`on_message` for each ``(key, seq, publisher)`` of ``messages``, in order,
        all arrived at ``now_s`` [s] (one lock for all)."""
        with self._lock:
            for key, seq, publisher in messages:
                self._seen(key, seq, publisher)

    def _seen(self, key: str, seq: int, publisher: str) -> int:
        s = self._streams.get((key, publisher))
        if s is None:
            self._streams[(key, publisher)] = _Stream(seq + 1)
            return 0
        if seq < s.next_seq:  # a new publisher on the key (a restart), or a duplicate
            if seq + 1 < s.next_seq:
                self.restarts[key] = self.restarts.get(key, 0) + 1
            s.next_seq = seq + 1
            return 0
        lost, s.next_seq = seq - s.next_seq, seq + 1
        if lost:
            self.totals[key] = self.totals.get(key, 0) + lost
            self.holes[key] = self.holes.get(key, 0) + 1
            self._new[key] = self._new.get(key, 0) + lost
        return lost

    def link(self, up: bool, now_s: float) -> None:
        """The link to the router went ``up`` or down at ``now_s`` [s]."""
        with self._lock:
            if not up and self._down_since_s is None:
                self._down_since_s, self._down_reported = now_s, False
            elif up:
                self._down_since_s = None

    @property
    def link_down(self) -> bool:
        return self._down_since_s is not None

    def tick(self, now_s: float) -> HoleReport | None:
        """The report due at ``now_s``: the link gone down, or messages found missing since
        the last tick, as one active report; once neither holds, one report that the losses
        stopped; None when nothing changed."""
        with self._lock:
            new, self._new = self._new, {}
            total = sum(self.totals.values())
            went_down = self._down_since_s is not None and not self._down_reported
            if went_down or new:
                self._reported_active = self._down_reported = True
                parts = []
                if self._down_since_s is not None:
                    parts.append(f"the link to the router is down (for {now_s - self._down_since_s:.1f} s): "
                                 "everything sent meanwhile is lost; counted when it is back")
                if new:
                    parts.append("lost " + ", ".join(f"{n} on {k}" for k, n in
                                                     sorted(new.items(), key=lambda kv: -kv[1])))
                return HoleReport(True, next(iter(new)) if len(new) == 1 and not went_down else "", total,
                                  f"{'; '.join(parts)} ({total} lost so far): messages are not reaching the logger")
            if self._reported_active and self._down_since_s is None:
                self._reported_active = False
                return HoleReport(False, "", total, f"every stream whole again ({total} messages lost so far)")
            return None

    def metadata(self) -> dict[str, str]:
        """The ``rover.holes`` record of a log: messages lost per key, ``total`` and
        ``holes`` (how many), and ``link_down_at_end`` (the link to the router was down
        when the log ended: what was sent meanwhile is lost and not counted)."""
        with self._lock:
            record = {key: str(n) for key, n in sorted(self.totals.items())}
            record["total"] = str(sum(self.totals.values()))
            record["holes"] = str(sum(self.holes.values()))
            record["link_down_at_end"] = str(self._down_since_s is not None).lower()
        return record
