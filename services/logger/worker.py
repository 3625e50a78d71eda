"""A bounded queue drained by one thread: what sits between a zenoh callback and slow work.

The callback side (:meth:`QueueWorker.put`) only appends or counts; it never blocks and
never raises. It is bounded by item count and, when ``size`` is given, by bytes (``size(item)``
summed over the waiting items). The worker thread calls ``handle(item)`` for each item in
order and ``tick()`` regularly (every ``TICK_EVERY`` items and whenever the queue runs
empty), and reports drops through ``on_drops(total, final)`` from its own thread, never
silently. Items offered after :meth:`stop` (or after a failure) are counted in ``late``.

An exception of a type in ``fatal`` (from ``handle``, ``tick`` or ``finish``) ends the work:
nothing more is accepted, what is queued is discarded and counted in ``discarded``,
``on_fatal(exc)`` is called and ``finish`` is not. Any other exception is one bad item (or
one bad tick), given to ``on_error``, and the work goes on.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Callable

__all__ = ["QueueWorker"]

IDLE_SLEEP_S = 0.002  # the thread polls an empty queue this often [s]
TICK_EVERY = 1024  # items between two ticks while the queue is busy
PULL_EVERY = 256  # with a pull: items handled between two pulls (a few ms of work)


class QueueWorker:
    """``handle(item)`` in a thread for every item put, at most ``capacity`` items (and
    ``capacity_bytes`` of ``size(item)``) waiting.

    ``on_error(exc)`` is called for an exception in ``handle`` or ``tick`` (the item is
    skipped); ``finish()`` runs in the thread after the last item on :meth:`stop`. With
    ``pull``, the thread also fetches the items itself: ``pull()`` puts what has arrived
    (through :meth:`put`, so the bounds and counts hold) and returns how many it took; it is
    called between batches of PULL_EVERY items, and until it takes none once stopping.
    """

    def __init__(self, handle: Callable, capacity: int, name: str = "worker",
                 tick: Callable[[], None] | None = None,
                 on_drops: Callable[[int, bool], None] | None = None,
                 on_error: Callable[[Exception], None] | None = None,
                 finish: Callable[[], None] | None = None,
                 capacity_bytes: int | None = None, size: Callable[[object], int] | None = None,
                 fatal: tuple[type[BaseException], ...] = (),
                 on_fatal: Callable[[BaseException], None] | None = None,
                 pull: Callable[[], int] | None = None):
        if (capacity_bytes is None) != (size is None):
            raise ValueError("capacity_bytes and size go together")
        self.capacity = capacity
        self.capacity_bytes = capacity_bytes
        self.received = 0  # items offered before stop, dropped ones included
        self.dropped = 0  # refused: the queue was full (by count or by bytes)
        self.late = 0  # offered after stop or after a failure: not handled
        self.discarded = 0  # queued, then not handled (a failure, or the stop deadline)
        self.errors = 0
        self.failure: BaseException | None = None  # the fatal exception, if one ended the work
        self._handle, self._tick, self._finish = handle, tick, finish
        self._on_drops, self._on_error, self._on_fatal = on_drops, on_error, on_fatal
        self._size = size
        self._pull = pull
        self._fatal = fatal
        self._queue: collections.deque = collections.deque()
        self._lock = threading.Lock()  # put() may be called from several zenoh threads
        self._bytes_in = 0  # sizes accepted (under the lock)
        self._bytes_out = 0  # sizes taken by the worker (its thread only)
        self._stopping = threading.Event()
        self._stop_asked = threading.Event()  # stop() was called (with a pull: the last one is due)
        self._deadline: float | None = None  # monotonic time after which stop() stops draining
        self._reported_drops = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def put(self, item) -> bool:
        """Enqueue ``item`` (any thread); False if it was not (full, stopping or failed)."""
        return self.put_many((item,)) == 1

    def put_many(self, items) -> int:
        """Enqueue ``items`` in order, each as :meth:`put` would (one lock for all); how
        many were enqueued."""
        queue, size, taken = self._queue, self._size, 0
        with self._lock:
            if self._stopping.is_set():
                self.late += len(items)
                return 0
            self.received += len(items)
            for item in items:
                if len(queue) >= self.capacity:
                    self.dropped += 1
                    continue
                n = 0
                if size is not None:
                    n = size(item)
                    if self._bytes_in - self._bytes_out + n > self.capacity_bytes:
                        self.dropped += 1
                        continue
                    self._bytes_in += n
                queue.append((item, n))  # its size with it: counted out without a second call
                taken += 1
        return taken

    @property
    def backlog(self) -> int:
        return len(self._queue)

    @property
    def backlog_bytes(self) -> int:
        """Bytes waiting (0 without ``size``)."""
        return self._bytes_in - self._bytes_out

    def start(self) -> "QueueWorker":
        self._thread.start()
        return self

    def fail(self) -> None:
        """Accept nothing more from now on (the work goes on with what is queued)."""
        self._stopping.set()

    def stop(self, timeout_s: float = 60.0, grace_s: float = 5.0) -> bool:
        """Refuse new items (with ``pull``: after one last pull of what has arrived), handle
        what is queued for at most ``timeout_s`` (the rest is discarded and counted), run
        ``finish`` and join the thread (``grace_s`` more for ``finish``). True if the thread
        has ended."""
        with self._lock:
            self._deadline = time.monotonic() + timeout_s
            self._stop_asked.set()
            if self._pull is None:
                self._stopping.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s + grace_s)
        elif self._thread.ident is None:  # never started: drain here
            self._run()
        return not self._thread.is_alive()

    def _run(self) -> None:
        try:
            self._work()
            if self._finish:
                self._finish()
        except self._fatal as exc:
            self._stopping.set()
            self.failure = exc
            self._discard()
            if self._on_fatal:
                self._on_fatal(exc)

    def _discard(self) -> None:
        while self._queue:
            self._bytes_out += self._queue.popleft()[1]
            self.discarded += 1

    def _work(self) -> None:
        queue, handle, pull = self._queue, self._handle, self._pull
        n = 0
        while True:
            last = self._stop_asked.is_set()  # asked before this pull began: it is the last
            pulled = pull() if pull is not None else 0
            if pull is not None and last and not self._stopping.is_set():
                self._stopping.set()  # later items are late
            batch = PULL_EVERY if pull is not None else -1  # without a pull: the whole queue
            while queue and batch:
                batch -= 1
                if self._deadline is not None and time.monotonic() > self._deadline:
                    self._discard()  # stop()'s deadline: counted, then finish
                    break
                item, n_bytes = queue.popleft()
                self._bytes_out += n_bytes
                try:
                    handle(item)
                except self._fatal:
                    raise
                except Exception as exc:  # one bad item must not end the worker
                    self.errors += 1
                    if self._on_error:
                        self._on_error(exc)
                n += 1
                if n % TICK_EVERY == 0:
                    self._housekeeping(False)
            if queue or (pulled and not self._stopping.is_set()):
                continue  # more to pull or to handle
            self._housekeeping(False)
            if self._stopping.is_set():
                break
            time.sleep(IDLE_SLEEP_S)
        self._housekeeping(True)

    def _housekeeping(self, final: bool) -> None:
        if self._tick:
            try:
                self._tick()
            except self._fatal:
                raise
            except Exception as exc:  # e.g. a flush that failed once: counted, reported
                self.errors += 1
                if self._on_error:
                    self._on_error(exc)
        dropped = self.dropped
        if self._on_drops and (dropped != self._reported_drops or (final and dropped)):
            self._reported_drops = dropped
            self._on_drops(dropped, final)
