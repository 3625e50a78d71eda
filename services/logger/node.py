"""`rover logger`: record everything on ``rover/<id>/**`` into one MCAP file per run.

There is no callback thread: the writer thread takes the samples from the subscription
itself (``Bus.subscribe_polled``, up to PULL_BATCH at once), appends ``(payload, key,
receive time)`` to a queue bounded in samples and in bytes, and converts MessagePack to JSON
and writes from it (:class:`~services.logger.mcaplog.LogWriter`), taking again every few
hundred messages: one Python thread per message instead of a hand-over between two. A full queue drops the sample, counts it and
reports it as a ``queue_overflow`` fault; a payload that does not decode is recorded raw,
counted and reported (``decode``, ``nonfinite``, ``unknown_key``); a key past the channel cap
is counted and reported (``channel_overflow``). SIGINT/SIGTERM finish the file (index and
summary) within ``--stop-timeout``; samples arriving after that are counted (``late``).

The log is honest about what never arrived (services.logger.holes): every message carries
its publisher's ``seq``, so a jump is a hole of that many lost messages (a link outage, a
drop under congestion). A ``log_hole`` fault is active while messages are being lost (the
router's liveliness token gone: the link to it is down; or holes found since the last
check, with the total so far as its count) and cleared when every stream is whole again;
the totals per key are the ``rover.holes`` record of the file (`rover log info`) and the
summary line's ``lost in holes``.

The logger never lies about its file: an I/O error (a full disk, EIO), in a write or in the
periodic flush, is an ``io_error`` fault; the logger then drops its liveliness token and
its subscription, writes nothing more into the file, prints its summary and a ``LOST`` line
and exits 1. What it had flushed stays in the file: ``rover log recover`` reads it back.

Every log carries what made it (:func:`provenance`): the config files (every file of the
bundled configs/ directory, the rover files, soils, scenarios, the sensors' F/T calibration
and controller.toml among them, ./calibration.toml when there is one, and each ``--attach
FILE``) as attachments ``config/<path>``, and a ``rover.provenance`` metadata record: the
git commit, the versions of Python and of the packages, and ``config_sha256``, one digest of
all the attached files (``rover report`` compares it across the logs it pools).
"""

from __future__ import annotations

import argparse
import errno
import hashlib
import io
import platform
import subprocess
import os
import sys
import threading
import time
from pathlib import Path
from typing import BinaryIO

import msgspec

from services.bus import Bus, add_bus_args, bus_config_from_args, stop_on_signals
from services.logger import create_fresh, fresh_path
from services.config import CONFIG_DIR, config_name
from services.logger.holes import HOLE_CODE, Holes
from services.logger.mcaplog import CHANNEL_OVERFLOW, CLOCKS, FLUSH_INTERVAL_S, MAX_CHANNELS, LogWriter
from services.logger.runlog import RunLog
from services.runs import RunStates
from services.logger.worker import QueueWorker

__all__ = ["configure", "main", "Recorder", "run_path", "open_run", "FailingFile", "provenance",
           "QUEUE_CAPACITY", "QUEUE_BYTES", "STOP_TIMEOUT_S", "ITEM_OVERHEAD"]

QUEUE_CAPACITY = 200_000  # samples waiting for the writer (about 3 s at the measured peak rate)
QUEUE_BYTES = 64 << 20  # bytes waiting for the writer: 64 MiB, about 200,000 of the stack's samples
ITEM_OVERHEAD = 200  # bytes a queued sample costs beside its payload and key (tuple, objects)
STOP_TIMEOUT_S = 20.0  # on SIGINT: write the queue for at most this long, then the index [s]
SERVICE = "logger"
HOLE_CHECK_S = 0.1  # how often silent keys are looked for [s]
PULL_BATCH = 1024  # samples the writer thread takes from the subscription at once


class _Seq(msgspec.Struct):
    """What hole counting reads of a message: its seq (and a fault's service)."""

    seq: int = -1
    service: str = ""


_SEQ = msgspec.msgpack.Decoder(_Seq)


def run_path(out: str | None, directory: str | None, run: str | None) -> Path:
    """The file of this run: ``out``, else ``<directory>/<run>.mcap`` (run defaults to the
    local start time, ``run-YYYYmmdd-HHMMSS``); numbered if that file exists (fresh_path)."""
    return fresh_path(_wanted(out, directory, run))


def _wanted(out: str | None, directory: str | None, run: str | None) -> Path:
    if out:
        return Path(out)
    name = run or time.strftime("run-%Y%m%d-%H%M%S")
    return Path(directory or "runs") / f"{name}.mcap"


class FailingFile(io.RawIOBase):
    """A raw file that fails like a full (or broken) disk once ``limit`` bytes are written:
    the write that crosses the limit is partial, the next raises ``OSError(code)``. For
    testing the logger's I/O failure path (``--test-fail-after``) without filling a disk."""

    def __init__(self, raw: io.RawIOBase, limit: int, code: int = errno.ENOSPC):
        self._raw, self._left, self._code = raw, limit, code

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:  # the mcap writer asks where it is (tell)
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        return self._raw.seek(offset, whence)

    def write(self, data) -> int:
        if self._left <= 0:
            raise OSError(self._code, os.strerror(self._code))
        n = self._raw.write(bytes(memoryview(data)[:self._left]))
        self._left -= n
        return n

    def close(self) -> None:
        self._raw.close()
        super().close()


def open_run(out: str | None, directory: str | None, run: str | None,
             fail_after: int | None = None, fail_errno: int = errno.ENOSPC) -> tuple[Path, BinaryIO]:
    """Create the run's file exclusively (``<stem>.<n>.mcap`` if taken, never over another
    file); with ``fail_after``, writes fail with ``fail_errno`` past that many bytes."""
    wanted = _wanted(out, directory, run)
    wanted.parent.mkdir(parents=True, exist_ok=True)
    if fail_after is None:
        return create_fresh(wanted)
    return create_fresh(wanted, lambda p: io.BufferedWriter(
        FailingFile(open(p, "xb", buffering=0), fail_after, fail_errno)))


class Recorder:
    """The logger's queue and writer thread around a :class:`LogWriter`.

    With ``take`` (``Bus.subscribe_polled``) the writer thread takes the samples itself;
    ``on_sample(payload, key)`` enqueues one (a test, or a callback): both stamp the receive
    time, count holes and enqueue. ``fault(code, reason, key, count, force=False)`` reports
    drops, undecodable payloads, channel overflow and write errors (``Bus.fault`` in the
    service). An OSError of the file ends the recording: ``failure`` holds it, nothing more
    is written or accepted, and ``on_failure(exc)`` is called from the writer thread.
    """

    def __init__(self, writer: LogWriter | None, fault=None, capacity: int = QUEUE_CAPACITY,
                 capacity_bytes: int = QUEUE_BYTES, on_failure=None, runs: RunLog | None = None,
                 holes: Holes | None = None, take=None):
        self.writer = writer  # None between the runs of `--serve` (runs)
        self.last_writer = writer  # the newest file's writer, for the summary
        self.runs = runs
        self.between_runs = 0  # messages that arrived with no file open (--serve): not recorded
        self.holes = holes or Holes()
        self._fault = fault or (lambda *a, **k: None)
        self._on_failure = on_failure
        self._worker = QueueWorker(self._write, capacity, "mcap-writer", tick=self._tick,
                                   on_drops=self._report_drops, on_error=self._report_error,
                                   finish=self._finish, capacity_bytes=capacity_bytes,
                                   size=_item_size, fatal=(OSError,), on_fatal=self._failed,
                                   pull=None if take is None else self._pull)
        self._take = take
        self.capacity = capacity
        self.capacity_bytes = capacity_bytes

    @property
    def received(self) -> int:
        return self._worker.received

    @property
    def dropped(self) -> int:
        return self._worker.dropped

    @property
    def errors(self) -> int:
        return self._worker.errors

    @property
    def late(self) -> int:
        """Samples that arrived after stop (or after a failure): not recorded."""
        return self._worker.late

    @property
    def discarded(self) -> int:
        """Samples queued but not written: an I/O failure, or the stop deadline."""
        return self._worker.discarded

    @property
    def failure(self) -> BaseException | None:
        return self._worker.failure

    def on_sample(self, payload: bytes, key: str) -> None:
        """A sample has arrived: count holes, enqueue ``(payload, key, receive time)`` or count a drop."""
        self._arrived([(payload, key)], time.time_ns(), time.monotonic())

    def _arrived(self, samples: list[tuple[bytes, str]], receive_ns: int, now_s: float) -> None:
        """Samples ``(payload, key)`` arrived at ``receive_ns`` (``now_s`` monotonic): queued in
        order (or counted as drops), every message's seq counted for holes."""
        self._worker.put_many([(payload, key, receive_ns) for payload, key in samples])
        seqs, decode = [], _SEQ.decode
        for payload, key in samples:
            try:
                m = decode(payload)
            except msgspec.DecodeError:
                continue  # recorded raw and reported by the writer
            if m.seq >= 0:
                seqs.append((key, m.seq, m.service))
        self.holes.on_messages(seqs, now_s)

    def _pull(self) -> int:
        """The writer thread takes what has arrived on the subscription (``take``, services.bus
        Bus.subscribe_polled), all received at this pull's time; returns how many."""
        samples = self._take(PULL_BATCH)
        if samples:
            self._arrived(samples, time.time_ns(), time.monotonic())
        return len(samples)

    def check_holes(self, now_s: float) -> None:
        """Report holes (services.logger.holes) as a ``log_hole`` fault: active while
        messages are being lost, with the total so far as its count, then cleared."""
        report = self.holes.tick(now_s)
        if report is not None:
            self._fault(HOLE_CODE, report.reason, report.key, report.total, active=report.active)

    def start(self) -> "Recorder":
        self._worker.start()
        return self

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> bool:
        """Count later samples as late, write what is queued (for at most ``timeout_s``: the
        rest is discarded, counted), finish the file (index, summary, counts); True if the
        writer thread has ended."""
        return self._worker.stop(timeout_s)

    def stats(self) -> dict[str, int]:
        """The recorder's counts so far (the whole logger's, with --serve every run's)."""
        return {"received": self.received, "dropped": self.dropped, "write_errors": self.errors,
                "late": self.late, "discarded": self.discarded, "between_runs": self.between_runs,
                "holes_lost": self.holes.lost}

    def _tick(self) -> None:
        if self.writer is not None:
            self.writer.tick()

    def _write(self, item: tuple[bytes, str, int]) -> None:
        payload, key, log_time = item
        if self.runs is not None and self.runs.wants(key):  # may finish a file, open the next
            self.writer = self.runs.see(payload, key, self.writer)
            self.last_writer = self.writer or self.last_writer
        if self.writer is None:
            self.between_runs += 1
            return
        error = self.writer.write(payload, key, log_time)
        if error is not None:
            code, reason = error.split(": ", 1)
            if code == CHANNEL_OVERFLOW:
                self._fault(code, reason, key, self.writer.channel_overflow)
            else:
                self._fault(code, f"recorded raw: {reason}", key, self.writer.undecodable[code])

    def _report_drops(self, dropped: int, final: bool) -> None:
        self._fault("queue_overflow", f"{dropped} messages dropped so far: the writer did not keep up "
                    f"(queue of {self.capacity} samples, {self.capacity_bytes} bytes)", "", dropped,
                    force=final)

    def _report_error(self, exc: Exception) -> None:
        self._fault("write", f"{type(exc).__name__}: {exc}", "", self.errors)

    def _failed(self, exc: BaseException) -> None:
        if self._on_failure:
            self._on_failure(exc)

    def _finish(self) -> None:
        if self.writer is not None:
            self.finish_file(self.writer)

    def finish_file(self, writer: LogWriter) -> None:
        """Finish ``writer``'s file with the holes so far (``rover.holes``) and the counts."""
        writer.add_metadata("rover.holes", self.holes.metadata())
        writer.finish(self.stats())


PACKAGES = ("rover-stack", "eclipse-zenoh", "msgspec", "mcap", "foxglove-sdk", "mcap-ros2-support", "numpy",
            "numba", "scipy", "rerun-sdk")


def _git_commit(where: Path) -> str:
    try:
        out = subprocess.run(["git", "-C", str(where), "describe", "--always", "--dirty", "--abbrev=40"],
                             capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown (not a git checkout)"


def provenance(extra: list[str] | tuple[str, ...] = (), config_dir: Path = CONFIG_DIR,
               cwd: Path | None = None) -> tuple[dict[str, str], list[tuple[str, bytes]]]:
    """``(metadata, attachments)`` of a run: the ``rover.provenance`` record and the config
    files as ``(name, bytes)``: configs/ (bundled), ./calibration.toml if present, ``extra``."""
    from importlib import metadata as md
    cwd = Path.cwd() if cwd is None else cwd
    files: list[tuple[str, bytes]] = []
    for path in sorted(p for p in config_dir.rglob("*") if p.is_file()):
        files.append((f"config/{path.relative_to(config_dir).as_posix()}", path.read_bytes()))
    local = [cwd / "calibration.toml"] if (cwd / "calibration.toml").is_file() else []
    for path in [*local, *(Path(e) for e in extra)]:
        files.append((f"config/{path.as_posix().lstrip('/')}", path.read_bytes()))
    digest = hashlib.sha256()
    for name, data in files:
        digest.update(name.encode() + b"\0" + hashlib.sha256(data).digest())
    versions = {}
    for name in PACKAGES:
        try:
            versions[f"version.{name}"] = md.version(name)
        except md.PackageNotFoundError:
            versions[f"version.{name}"] = "not installed"
    meta = {"git_commit": _git_commit(Path(__file__).resolve().parent), "python": platform.python_version(),
            **versions, "config_sha256": digest.hexdigest(), "config_files": str(len(files)),
            "attached": ",".join(str(e) for e in [*local, *extra])}
    return meta, files


def _item_size(item: tuple[bytes, str, int]) -> int:
    return len(item[0]) + len(item[1]) + ITEM_OVERHEAD


def _errno_name(exc: BaseException) -> str:
    code = getattr(exc, "errno", None)
    return errno.errorcode.get(code, type(exc).__name__) if code is not None else type(exc).__name__


def configure(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--out", metavar="PATH", help="the MCAP file to write")
    where.add_argument("--dir", metavar="DIR", help="directory of runs (default runs/); file <DIR>/<RUN>.mcap")
    parser.add_argument("--run", metavar="NAME", help="run name (default run-<local start time>)")
    parser.add_argument("--rover", metavar="FILE", help="the run's rover file: named in the "
                        "log's rover.run metadata (where `rover report RUN.mcap` finds it)")
    parser.add_argument("--queue", type=int, default=QUEUE_CAPACITY, metavar="N",
                        help=f"samples that may wait for the writer (default {QUEUE_CAPACITY})")
    parser.add_argument("--queue-bytes", type=int, default=QUEUE_BYTES, metavar="BYTES",
                        help=f"bytes that may wait for the writer, payloads plus {ITEM_OVERHEAD} per "
                             f"sample (default {QUEUE_BYTES}: 64 MiB)")
    parser.add_argument("--max-channels", type=int, default=MAX_CHANNELS, metavar="N",
                        help=f"channels of the file; messages on further keys are counted, not recorded "
                             f"(default {MAX_CHANNELS})")
    parser.add_argument("--flush-interval", type=float, default=FLUSH_INTERVAL_S, metavar="S",
                        help=f"close the chunk and flush the file this often [s] (default {FLUSH_INTERVAL_S})")
    parser.add_argument("--clock", choices=CLOCKS, default="auto",
                        help="log time: the messages' stamps (a simulated run's own clock), the receive "
                             "time (stamps on the wall clock), or auto: stamps far from the wall clock "
                             "mean a simulated run (default)")
    parser.add_argument("--serve", action="store_true",
                        help="stay up across runs: one file per RunRequest on rover/<id>/run/request "
                             "(its log path; services.runs), none before the first")
    parser.add_argument("--attach", action="append", default=[], metavar="FILE",
                        help="attach this file to the log too (a config or calibration in use; repeatable)")
    parser.add_argument("--stop-timeout", type=float, default=STOP_TIMEOUT_S, metavar="S",
                        help=f"on SIGINT/SIGTERM, write the queue for at most this long [s] "
                             f"(default {STOP_TIMEOUT_S:g}; `rover up` waits for it)")
    # fault injection for tests and bench/faults.py: the file fails like a full disk
    parser.add_argument("--test-fail-after", type=int, metavar="BYTES", help=argparse.SUPPRESS)
    parser.add_argument("--test-errno", default="ENOSPC", choices=["ENOSPC", "EIO"], help=argparse.SUPPRESS)
    add_bus_args(parser)


def main(args: argparse.Namespace) -> int:
    for name in ("queue", "queue_bytes", "max_channels"):
        if getattr(args, name) <= 0:
            print(f"rover logger: --{name.replace('_', '-')} must be > 0", file=sys.stderr)
            return 2
    config = bus_config_from_args(args)
    run_meta = {"rover": config_name(args.rover)} if args.rover else {}  # a bad file: refused here
    try:
        meta, attachments = provenance(args.attach)
    except OSError as exc:
        print(f"rover logger: --attach {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    files: dict[LogWriter, tuple[Path, BinaryIO]] = {}  # every writer's file (closed ones too)

    def new_writer(keys, out: str | None, run: str | None) -> LogWriter:
        """A run's file, created exclusively, with its provenance (OSError if it cannot be)."""
        path, stream = open_run(out, args.dir, run, args.test_fail_after, getattr(errno, args.test_errno))
        try:
            writer = LogWriter(stream, keys, {"run": run or path.stem, **run_meta,
                                               "started_unix_ns": str(time.time_ns())},
                               flush_interval_s=args.flush_interval, max_channels=args.max_channels,
                               clock=args.clock)
            writer.add_metadata("rover.provenance", meta)
            for name, data in attachments:
                writer.add_attachment(name, data)
        except OSError:
            stream.close()
            raise
        files[writer] = (path, stream)
        return writer

    writer: LogWriter | None = None
    recorder: Recorder | None = None
    finished = False
    try:
        with Bus(config, SERVICE) as bus:
            # Faults are put by the main thread, never by the writer thread: the writer is the
            # only reader of the subscription's FIFO, and a put that waits (the fault key
            # blocks when congested) while that FIFO is full and holds zenoh's receiving
            # waited forever (issue 28: bench/logger.py's logger hung at a queue_overflow).
            faults: dict[tuple[str, str], tuple] = {}  # (code, key) -> the newest report
            faults_lock = threading.Lock()

            def fault(code, reason, key="", count=1, force=False, active=True):  # any thread
                with faults_lock:
                    held = faults.pop((code, key), None)  # superseded (counts are running totals)
                    faults[(code, key)] = (reason, count, force or (held is not None and held[2]), active)

            def send_faults() -> None:  # the main thread
                with faults_lock:
                    due = list(faults.items())
                    faults.clear()
                for (code, key), (reason, count, force, active) in due:
                    bus.fault(code, reason, key=key, count=count, force=force, active=active)

            def failed(exc: BaseException) -> None:  # the writer thread, once
                last = recorder.last_writer
                fault("io_error", f"{_errno_name(exc)}: {exc}: recording into {_path(files, last)} "
                      f"stopped; {last.flushed if last else 0} messages are in the file (rover log "
                      "recover)", force=True)
                stop.set()

            runs = None
            if args.serve:
                states = RunStates(bus, SERVICE)

                def finish_file(done: LogWriter) -> None:
                    recorder.finish_file(done)
                    files[done][1].close()

                runs = RunLog(bus.keys, lambda request: new_writer(bus.keys, request.log or None, request.run),
                              finish_file, states.say)
            else:
                try:
                    writer = new_writer(bus.keys, args.out, args.run)
                except OSError as exc:  # the file's header did not fit: nothing recorded
                    print(f"logger: LOST: {_errno_name(exc)} ({exc}) writing {exc.filename or args.out}: "
                          "nothing recorded", file=sys.stderr, flush=True)
                    return 1
            # no callback thread: the writer thread takes the samples itself (one thread, no
            # hand-over per sample)
            take = bus.subscribe_polled(bus.keys.all)
            recorder = Recorder(writer, fault, args.queue, args.queue_bytes, on_failure=failed,
                                runs=runs, take=take).start()
            # the router's token: gone while the link to it is down (a hole that lasts)
            bus.watch_alive(lambda _, up: recorder.holes.link(up, time.monotonic()), bus.keys.alive("router"))
            bus.alive()
            print(f"logger: recording {bus.keys.all} into "
                  f"{'one file per run request' if args.serve else _path(files, writer)}", flush=True)
            try:
                while not stop.wait(HOLE_CHECK_S):
                    recorder.check_holes(time.monotonic())
                    send_faults()
            finally:
                send_faults()
                if recorder.failure is not None:
                    bus.close()  # the token and the subscription go at once: health checks see it
                finished = recorder.stop(args.stop_timeout)
                send_faults()  # the writer's last reports (the final drop count)
    finally:
        for _, stream in files.values():
            try:
                stream.close()  # after a failure, what is still buffered may not fit either
            except OSError:
                pass
    last = recorder.last_writer if recorder else None
    if last is None:  # --serve, and no run was requested
        print(f"logger: no run recorded (received {recorder.received}, between runs "
              f"{recorder.between_runs})", flush=True)
        return 0
    return _report(_path(files, last), last, recorder, finished)


def _path(files: dict, writer: LogWriter | None) -> Path | str:
    return files[writer][0] if writer in files else "(no file)"


def _report(path: Path, writer: LogWriter, recorder: Recorder, finished: bool) -> int:
    """The summary line (stdout) and, when anything was lost, a LOST line (stderr); the exit code."""
    undecodable = sum(writer.undecodable.values())
    holes = recorder.holes
    print(f"logger: {writer.flushed} messages in {path} (received {recorder.received}, "
          f"dropped {recorder.dropped}, recorded raw {undecodable}, channel overflow "
          f"{writer.channel_overflow}, late {recorder.late}, lost in holes {holes.lost})", flush=True)
    if holes.lost:
        worst = sorted(holes.totals.items(), key=lambda kv: -kv[1])[:4]
        print(f"logger: LOST on the way: {holes.lost} messages in {sum(holes.holes.values())} holes ("
              + ", ".join(f"{k} {n}" for k, n in worst) + (", ..." if len(holes.totals) > 4 else "")
              + ")", file=sys.stderr, flush=True)
    failure = recorder.failure
    if failure is not None:
        print(f"logger: LOST: {_errno_name(failure)} ({getattr(failure, 'strerror', None) or failure}) "
              f"writing {path}: recording stopped; the file holds the {writer.flushed} messages flushed "
              f"before the error, without an index (rover log recover {path} OUT.mcap); not recorded: "
              f"{writer.written - writer.flushed} written after the last flush, {recorder.discarded} "
              f"queued, {recorder.late} arriving later, {recorder.dropped} dropped", file=sys.stderr, flush=True)
        return 1
    if not finished or recorder.discarded:
        print(f"logger: LOST: the file was not finished within --stop-timeout: {recorder.discarded} "
              f"queued messages not written{'' if finished else '; no index (rover log recover)'}",
              file=sys.stderr, flush=True)
        return 1
    if recorder.dropped or recorder.errors or writer.channel_overflow:
        print(f"logger: LOST {recorder.dropped} messages, {recorder.errors} write errors, "
              f"{writer.channel_overflow} past the channel cap", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    from services.cli import main as cli_main
    sys.exit(cli_main(["logger", *sys.argv[1:]]))
