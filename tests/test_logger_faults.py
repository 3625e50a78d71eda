"""A logger that never lies: I/O errors end the recording loudly (fault, token gone, summary,
LOST line, exit 1) and leave a recoverable file; the queue is bounded in bytes, the channels
in number, late messages are counted, files are created exclusively, and `rover up` waits for
the logger to finish its file. The full disk is injected (services.logger.node.FailingFile,
``rover logger --test-fail-after``), never made."""

from __future__ import annotations

import errno
import io
import subprocess
import sys
import time

import msgspec
import pytest
from mcap.reader import make_reader

from schemas.keys import Keys
from schemas.messages import Fault, Imu, Vec3
from services.logger import create_fresh
from services.logger.mcaplog import LogWriter, read_log, recover
from services.logger.node import (
    ITEM_OVERHEAD, STOP_TIMEOUT_S, FailingFile, Recorder, open_run,
)
from services.logger.worker import QueueWorker
from tests.conftest import ROOT, wait_until

KEYS = Keys()
ENC = msgspec.msgpack.Encoder()


def imu(i: int) -> Imu:
    return Imu(stamp_ns=i * 1_000_000, seq=i, gyro=Vec3(0.0, 0.0, 0.1), accel=Vec3(0.0, 0.0, 9.81),
               mag=Vec3(0.0, 0.0, 0.0))


def failing(limit: int, code: int = errno.ENOSPC) -> tuple[io.BytesIO, io.BufferedWriter]:
    disk = io.BytesIO()
    return disk, io.BufferedWriter(FailingFile(disk, limit, code))


# -- the queue --------------------------------------------------------------------------------
def test_the_queue_is_capped_in_bytes_and_counts_drops_and_late_items():
    done = []
    w = QueueWorker(done.append, capacity=1000, capacity_bytes=10_000, size=len)
    assert all(w.put(b"x" * 1000) for _ in range(10))
    assert not w.put(b"x")  # 10,001 bytes would wait
    assert (w.received, w.dropped, w.backlog_bytes) == (11, 1, 10_000)
    w.start().stop()
    assert len(done) == 10 and w.backlog_bytes == 0
    assert not w.put(b"late") and not w.put(b"later")
    assert (w.late, w.received) == (2, 11)


def test_a_fatal_error_in_the_periodic_tick_ends_the_work_loudly():
    failures, finished, handled = [], [], []
    ticks = iter([None, None, OSError(errno.ENOSPC, "No space left on device")])

    def tick():
        exc = next(ticks, None)
        if exc:
            raise exc

    w = QueueWorker(handled.append, 100, tick=tick, finish=lambda: finished.append(1),
                    fatal=(OSError,), on_fatal=failures.append)
    for i in range(5):
        w.put(i)
    w.start()
    assert wait_until(lambda: failures, timeout=5)
    assert isinstance(w.failure, OSError) and w.failure.errno == errno.ENOSPC
    assert not w.put("after") and w.late == 1  # accepts nothing more
    assert w.stop(1.0) and finished == []  # the file is not finished over a failed disk


def test_a_non_fatal_tick_error_is_counted_and_the_work_goes_on():
    errors, handled = [], []
    calls = {"n": 0}

    def tick():
        calls["n"] += 1
        if calls["n"] == 1:
            raise ValueError("once")

    w = QueueWorker(handled.append, 100, tick=tick, on_error=errors.append).start()
    w.put(1)
    assert wait_until(lambda: handled == [1], timeout=5)
    w.put(2)
    w.stop()
    assert handled == [1, 2] and w.errors == 1 and isinstance(errors[0], ValueError)


def test_stop_writes_for_at_most_its_timeout_then_finishes_and_counts_the_rest():
    finished = []
    w = QueueWorker(lambda item: time.sleep(0.01), 10_000, finish=lambda: finished.append(1))
    for i in range(1000):  # 10 s of work
        w.put(i)
    w.start()
    t0 = time.monotonic()
    assert w.stop(timeout_s=0.2)
    assert time.monotonic() - t0 < 3.0
    assert finished == [1] and w.discarded > 900


# -- the writer -------------------------------------------------------------------------------
def test_channels_are_capped_and_the_overflow_counted(tmp_path):
    path = tmp_path / "junk.mcap"
    with open(path, "wb") as f:
        w = LogWriter(f, KEYS, max_channels=10)
        assert w.write(ENC.encode(imu(0)), KEYS.imu, 1) is None
        results = [w.write(b"junk", f"{KEYS.root}/junk/{i}", 2 + i) for i in range(50)]
        assert w.write(ENC.encode(imu(1)), KEYS.imu, 100) is None  # known channels go on
        w.finish()
    assert sum(r.startswith("channel_overflow:") for r in results) == 50 - 4  # 1 + 2 x 4 + 1 = 10
    assert w.channel_overflow == 46
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
    assert len(summary.channels) <= 10
    assert meta["rover.logger"]["channel_overflow"] == "46"
    assert [m.message for m in read_log(path) if m.message is not None] == [imu(0), imu(1)]


def test_a_full_disk_leaves_every_flushed_message_recoverable(tmp_path):
    disk, stream = failing(60_000)
    w = LogWriter(stream, KEYS, flush_interval_s=0.0)
    with pytest.raises(OSError) as raised:
        for i in range(100_000):
            w.write(ENC.encode(imu(i)), KEYS.imu, i)
            if i % 50 == 49:
                w.tick()
    assert raised.value.errno == errno.ENOSPC
    assert 0 < w.flushed < w.written
    src, dst = tmp_path / "full.mcap", tmp_path / "ok.mcap"
    src.write_bytes(disk.getvalue())
    assert 50_000 < len(disk.getvalue()) <= 60_000  # the writer rewrites a chunk's lengths in place
    result = recover(src, dst)
    assert result.truncated and result.messages >= w.flushed
    assert [m.message for m in read_log(dst)] == [imu(i) for i in range(result.messages)]


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO])
def test_the_recorder_stops_at_the_first_io_error_and_says_what_is_in_the_file(tmp_path, code):
    disk, stream = failing(300_000, code)  # several flushes fit, whatever the timing
    faults, failures = [], []
    rec = Recorder(LogWriter(stream, KEYS, flush_interval_s=0.0),
                   lambda c, reason, key="", count=1, force=False: faults.append(c),
                   on_failure=failures.append).start()
    i = 0
    while not failures and i < 200_000:
        rec.on_sample(ENC.encode(imu(i)), KEYS.imu)
        i += 1
        if i % 200 == 0:
            time.sleep(0.001)
    assert wait_until(lambda: failures, timeout=10)
    assert failures[0].errno == code and rec.failure is failures[0]
    rec.on_sample(ENC.encode(imu(i)), KEYS.imu)
    assert rec.late >= 1  # nothing accepted after the failure
    assert rec.stop(1.0)
    w = rec.writer
    assert w.flushed > 0 and rec.received == w.written + rec.discarded + rec.dropped
    src, dst = tmp_path / "f.mcap", tmp_path / "ok.mcap"
    src.write_bytes(disk.getvalue())
    assert recover(src, dst).messages >= w.flushed


def test_samples_after_stop_are_counted():
    rec = Recorder(LogWriter(io.BytesIO(), KEYS))
    rec.on_sample(ENC.encode(imu(0)), KEYS.imu)
    rec.start().stop()
    for i in range(3):
        rec.on_sample(ENC.encode(imu(i)), KEYS.imu)
    assert (rec.received, rec.late, rec.writer.written) == (1, 3, 1)


def test_the_recorder_caps_its_queue_in_bytes():
    rec = Recorder(LogWriter(io.BytesIO(), KEYS), capacity=1_000_000, capacity_bytes=1 << 20)
    payload = b"\x00" * (100 << 10)
    for _ in range(40):  # 4 MB offered to a 1 MiB queue (the writer thread is not started)
        rec.on_sample(payload, KEYS.imu)
    kept = (1 << 20) // (len(payload) + len(KEYS.imu) + ITEM_OVERHEAD)
    assert (rec.received, rec.dropped) == (40, 40 - kept)
    rec.start().stop()


# -- files ------------------------------------------------------------------------------------
def test_files_are_created_exclusively(tmp_path):
    (tmp_path / "run.mcap").write_bytes(b"an earlier run")
    path, f = open_run(str(tmp_path / "run.mcap"), None, None)
    f.close()
    assert path == tmp_path / "run.1.mcap" and (tmp_path / "run.mcap").read_bytes() == b"an earlier run"
    taken = []

    def racing(p):  # another process creates the name between our look and our open
        if not taken:
            taken.append(p)
            p.write_bytes(b"theirs")
        return open(p, "xb")

    path, f = create_fresh(tmp_path / "x.mcap", racing)
    f.close()
    assert path == tmp_path / "x.1.mcap" and (tmp_path / "x.mcap").read_bytes() == b"theirs"


# -- rover up waits for the logger ------------------------------------------------------------
class _FakeProc:
    """A service that has stopped when asked: ``poll`` None until its SIGINT."""

    def __init__(self, name: str):
        self.name = name
        self.returncode = None

    def poll(self):
        return self.returncode

    def send_signal(self, sig):
        self.returncode = 0

    def wait(self, timeout=None):
        return self.returncode


def test_rover_up_gives_the_logger_the_time_it_allows_itself(tmp_path, monkeypatch):
    from services.up import Stack

    waited: dict[str, float] = {}
    monkeypatch.setattr(Stack, "_wait", lambda self, proc, timeout_s: waited.__setitem__(proc.name, timeout_s))
    stack = Stack({}, tmp_path)
    stack.procs = {name: _FakeProc(name) for name in ("router", "logger", "sensors")}
    assert stack.stop() == []
    assert waited["logger"] > STOP_TIMEOUT_S  # the logger's own deadline, then its index
    assert waited["sensors"] == waited["router"] == 10.0


# -- a real logger process on a disk that fills up --------------------------------------------
def test_a_logger_on_a_full_disk_reports_drops_its_token_and_exits_non_zero(tmp_path, procs, router, bus):
    out, fixed = tmp_path / "full.mcap", tmp_path / "fixed.mcap"
    faults, alive = [], []
    bus.subscribe(bus.keys.fault("logger"), Fault, lambda m, k: faults.append(m))
    bus.watch_alive(lambda service, up: alive.append((service, up)))
    logger = procs.start("logger", "--out", str(out), "--connect", router, "--test-fail-after", "150000")
    assert wait_until(lambda: ("logger", True) in alive, timeout=15)
    pub = bus.publisher(KEYS.imu, reliable_block=True)
    sent = 0
    deadline = time.monotonic() + 20
    while logger.poll() is None and time.monotonic() < deadline:  # 1 kHz until the disk is full
        pub.put(imu(sent))
        sent += 1
        time.sleep(0.001)
    assert logger.wait(10) == 1, procs.output(logger)
    assert wait_until(lambda: ("logger", False) in alive, timeout=5)  # the token is gone
    assert any(f.code == "io_error" and "ENOSPC" in f.reason for f in faults), faults
    text = procs.output(logger)
    assert "logger: LOST: ENOSPC" in text and "Traceback" not in text, text
    summary = next(line for line in text.splitlines() if line.startswith("logger: ") and " messages in " in line)
    flushed = int(summary.split()[1])
    result = subprocess.run([sys.executable, "-m", "services.cli", "log", "recover", str(out), str(fixed)],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    recovered = list(read_log(fixed))
    assert len(recovered) >= flushed > 0  # everything the logger said was in the file
    got = [m.message.seq for m in recovered if isinstance(m.message, Imu)]
    assert got == list(range(len(got)))  # a prefix of what was sent


# -- the intake: the writer thread takes the samples itself ------------------------------------
def test_the_writer_thread_takes_every_sample_itself_in_order_and_counts_holes():
    """Recorder(take=...): no callback; every sample taken is written in order, a seq gap is
    a hole, and what waits when it stops gets one last take (later ones are late)."""
    sent = [i for i in range(5000) if i not in range(2000, 2010)]  # 10 lost on the way
    waiting = [(ENC.encode(imu(i)), KEYS.imu) for i in sent]
    taken = []

    def take(n: int):
        batch, waiting[:n] = waiting[:n], []
        taken.append(len(batch))
        return batch

    buf = io.BytesIO()
    rec = Recorder(LogWriter(buf, KEYS), take=take).start()
    assert wait_until(lambda: not waiting, timeout=30)
    waiting.append((ENC.encode(imu(5000)), KEYS.imu))  # there when it stops: taken once more
    assert rec.stop(10.0)
    waiting.append((ENC.encode(imu(5001)), KEYS.imu))
    assert rec._pull() == 1 and rec.late == 1  # after the stop: counted, not written
    assert max(taken) <= 1024 and (rec.received, rec.dropped) == (len(sent) + 1, 0)
    assert rec.holes.lost == 10
    got = [m.message.seq for m in read_log(_finished(buf))]
    assert got == sent + [5000]


def _finished(buf: io.BytesIO):
    import tempfile
    from pathlib import Path
    path = Path(tempfile.mkdtemp()) / "log.mcap"
    path.write_bytes(buf.getvalue())
    return path


def test_a_polled_subscription_gives_the_bus_samples_in_order(router):
    from services.bus import Bus, BusConfig

    with Bus(BusConfig(connect=[router]), "reader") as reader, Bus(BusConfig(connect=[router]), "writer") as writer:
        take = reader.subscribe_polled(reader.keys.all, capacity=64)
        pub = writer.publisher(writer.keys.imu, reliable_block=True)
        time.sleep(0.5)  # the subscription reaches the writer through the router
        got: list[tuple[bytes, str]] = []
        for i in range(50):
            pub.put(imu(i))
        assert wait_until(lambda: got.extend(take(16)) or len(got) >= 50, timeout=10)
        assert [msgspec.msgpack.decode(p, type=Imu).seq for p, _ in got] == list(range(50))
        assert {k for _, k in got} == {writer.keys.imu} and take(16) == []
