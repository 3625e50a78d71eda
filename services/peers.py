"""Who left the bus without a word: a ``peer_lost`` fault naming it (pure; no zenoh here).

Every service holds a liveliness token ``rover/<id>/alive/<name>`` (services.bus). Zenoh
takes it away in four cases: the service let it go on purpose (it stops, or its run is over),
it was killed, it froze past its session's lease, or its link was lost. Only the first is
no fault, and a service that lets its token go on purpose says so first: a ``leaving``
event on its fault key naming the token (:data:`LEAVING_CODE`, ``Fault.key``). A watcher
(`rover router`: it sees every session, the read-only ones too) feeds :class:`Peers` the
tokens and the goodbyes and reports, at each :meth:`Peers.tick`:

- a token gone with no goodbye within ``grace_s`` of it (either order: the goodbye and the
  token travel apart) as an active ``peer_lost`` fault naming the peer;
- the fault cleared once every lost peer holds its token again (a frozen one that thaws and
  reconnects, a restarted one, the link back).

Time is injected (seconds, any monotonic clock).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

__all__ = ["Peers", "PeerReport", "PEER_LOST_CODE", "LEAVING_CODE", "GRACE_S"]

PEER_LOST_CODE = "peer_lost"  # the fault of a token gone without a goodbye
LEAVING_CODE = "leaving"  # the event a service sends before it lets its token go on purpose
# How far apart a goodbye and its token's going may arrive and still match [s]: they travel
# on one link, but are handed to different threads of the watcher (chosen: 50 times the
# few ms they are apart on a loaded machine; a lease is 1 s or more, so a loss is still
# reported well within two leases)
GRACE_S = 0.5


@dataclass(frozen=True)
class PeerReport:
    """A ``peer_lost`` fault to send: ``active`` (a peer is lost) or cleared; ``name`` the
    peer concerned (the token's last segment); ``count`` peers lost so far."""

    active: bool
    name: str
    count: int
    reason: str


class Peers:
    """The tokens of the bus and the goodbyes of their holders; thread-safe (tokens and
    goodbyes arrive on zenoh's threads, :meth:`tick` on a timer)."""

    def __init__(self, grace_s: float = GRACE_S):
        self.grace_s = grace_s
        self.lost_count = 0  # tokens gone without a goodbye, so far
        self._alive: set[str] = set()
        self._goodbyes: dict[str, float] = {}  # name -> when it said it is leaving
        self._gone: dict[str, float] = {}  # name -> when its token went, no goodbye yet
        self._lost: set[str] = set()  # reported lost and not back
        self._lock = threading.Lock()

    @property
    def lost(self) -> set[str]:
        """The peers reported lost and not back."""
        with self._lock:
            return set(self._lost)

    def token(self, name: str, up: bool, now_s: float) -> None:
        """Peer ``name``'s token appeared (``up``) or went at ``now_s``."""
        with self._lock:
            if up:
                self._alive.add(name)
                self._gone.pop(name, None)
                self._goodbyes.pop(name, None)
                return
            self._alive.discard(name)
            said = self._goodbyes.pop(name, None)
            if said is None or now_s - said > self.grace_s:
                self._gone[name] = now_s

    def leaving(self, name: str, now_s: float) -> None:
        """Peer ``name`` says it lets its token go on purpose."""
        with self._lock:
            if self._gone.pop(name, None) is None:
                self._goodbyes[name] = now_s

    def tick(self, now_s: float) -> list[PeerReport]:
        """The reports due at ``now_s``: one per peer found lost, then one clearing once
        every lost peer is back."""
        reports = []
        with self._lock:
            for name, since in sorted(self._gone.items()):
                if now_s - since < self.grace_s:
                    continue
                del self._gone[name]
                self._lost.add(name)
                self.lost_count += 1
                reports.append(PeerReport(True, name, self.lost_count, (
                    f"{name} vanished: its liveliness token went without a goodbye (killed, frozen "
                    f"past its session's lease, or its link lost); lost now: {', '.join(sorted(self._lost))}")))
            back = self._lost & self._alive
            if back:
                self._lost -= back
                if not self._lost:
                    reports.append(PeerReport(False, sorted(back)[-1], self.lost_count,
                                              f"{', '.join(sorted(back))} back: every lost peer holds its token again"))
            for name, said in list(self._goodbyes.items()):  # a goodbye whose token stayed
                if now_s - said > self.grace_s:
                    del self._goodbyes[name]
        return reports
