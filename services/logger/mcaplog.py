"""The MCAP log format of the stack: writing, reading and recovering (no zenoh here).

Layout of a log (see docs/logging.md):

- one channel per bus key, topic = the key, message encoding ``json``, schema encoding
  ``jsonschema`` with the schema of schemas/json/<Type>.json (so the file opens in Foxglove);
- a payload that cannot be decoded into its key's type (bad MessagePack, schema violation,
  non-finite number, or a key with no known type) is kept: it goes on a second channel,
  topic ``<key>/_undecodable``, schema ``Undecodable``, as ``{"type", "error", "data"}`` with
  the original bytes in base64; nothing on the bus is lost;
- every message is written with a ``header`` first (``{"stamp": {"sec", "nsec"}, "frame_id"}``,
  its ``stamp_ns`` as the apps read time; schemas.jsonschema), which reading drops again;
- every channel carries metadata ``key`` (the original bus key) and ``type``;
- times (:class:`LogClock`): a simulated run (stamps far from the wall clock) is logged on
  its own clock, ``log_time`` = the stamp; a run stamped on the wall clock (the field) has
  ``log_time`` = the receive time [ns since the Unix epoch]. A message stamped on the wall
  clock in a simulated run (a fault, an undecodable payload) is logged at the newest stamp of
  the run's clock received before it. ``publish_time`` = ``log_time`` and ``sequence`` counts
  the channel's messages from 1 (the SDK's writer, below);
- Foxglove's well-known schemas beside the messages, derived from the truth: the rover's
  pose as ``foxglove.FrameTransform`` (world -> base_link, REP-103/105) on
  ``rover/<id>/foxglove/tf`` and the path driven as ``foxglove.PosesInFrame`` on
  ``rover/<id>/foxglove/path`` (channel metadata ``derived``); reading skips them;
- provenance (configs, calibration, commit, versions) as attachments and metadata
  (:meth:`LogWriter.add_attachment`, :meth:`LogWriter.add_metadata`);
- metadata record ``rover.run`` at the start, ``rover.logger`` (counts) on a clean finish;
- at most ``max_channels`` channels (raw ones included): a message on a key beyond that is
  not recorded and is counted in ``channel_overflow`` (junk keys cannot grow the file's
  summary or the writer's tables without bound).

The records are written by the Foxglove SDK's MCAP writer (foxglove-sdk, Rust: about 1.6 us
of CPU a message against 5-30 us for the ``mcap`` package's pure-Python writer); it sets
``publish_time`` to the log time and ``sequence`` to its own count per channel (the message's
stamp and ``seq`` are in its JSON). Chunks (zstd) are closed at least every
``flush_interval_s`` by :meth:`LogWriter.tick` (the SDK's flush: the chunk finished, the file
flushed to the OS), so a writer killed with SIGKILL loses at most that interval (plus what was
still queued); :func:`recover` rewrites such a file into a valid one. Reading and recovering
use the ``mcap`` package: a reader that is not the writer's library.
"""

from __future__ import annotations

import base64
import errno
import fnmatch
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterable, Iterator

import foxglove as fox
import foxglove.mcap as fox_mcap
import msgspec
from mcap.exceptions import InvalidMagic, McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer  # recover() rewrites a file with it

from schemas.jsonschema import FOXGLOVE_SCHEMAS, FRAME_IDS, JSON_DIR, logged_head, logged_type, to_message
from schemas.keys import Keys
from schemas.messages import MESSAGE_TYPES, rejection
from services.config import ConfigError
from services.logger.decode import checked_decoder
from services.logger.views import TruthViews

__all__ = [
    "MESSAGE_ENCODING", "SCHEMA_ENCODING", "UNDECODABLE", "UNDECODABLE_SUFFIX", "UNDECODABLE_SCHEMA",
    "FLUSH_INTERVAL_S", "MAX_CHANNELS", "CHANNEL_OVERFLOW", "LogWriter", "LogMessage", "read_log", "LogError", "key_matches", "recover",
    "RecoverResult", "LogClock", "CLOCKS", "DERIVED", "read_attachments", "schema_bytes",
]

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
UNDECODABLE = "Undecodable"
UNDECODABLE_SUFFIX = "/_undecodable"
FLUSH_INTERVAL_S = 0.15  # close the chunk and flush the file at least this often [s]
CHUNK_SIZE = 1 << 20  # a chunk is also closed when it reaches this size [bytes]
# Chunks in zstd (the SDK's default; it compresses inline, in the writer thread). The SDK's
# log calls alone on the bench's traffic (issue 28): 2.6 us a message and 38 B of file with
# zstd, 2.0 us and 57 B with lz4; but over the bus (`python bench/logger.py --rates
# 20000,30000`, alternated, same minutes) the lz4 logger lost messages in 3 of 4 runs and the
# zstd one in 0 of 2: zstd kept, with the smaller file. Foxglove and the mcap package read both.
COMPRESSION = fox_mcap.MCAPCompression.Zstd
# Channels of one log: a rover has about 20 keys (one per wheel for F/T, one fault key per
# service); chosen 50x that, and no file of junk keys past it.
MAX_CHANNELS = 1024
CHANNEL_OVERFLOW = "channel_overflow"  # the kind of a message not recorded for that
PROFILE = ""  # not a ROS profile
LIBRARY = "rover-logger"

CLOCKS = ("auto", "stamp", "receive")  # how log time is chosen (LogClock)
WALL_CLOCK_WINDOW_NS = 86_400 * 10**9  # a stamp within a day of the receive time is on the wall clock
MAX_PENDING = 10_000  # messages held until the log's clock is known (auto)
# stamped on the wall clock whatever the run's clock (Bus.fault, services.runs): never decide it
WALL_STAMPED = ("Fault", "RunRequest", "RunState")
MCAP_MAGIC = b"\x89MCAP0\r\n"  # the first bytes of every MCAP file (MCAP spec, "Magic")
DERIVED = "derived"  # channel metadata of the channels the logger derives (Foxglove's schemas)

UNDECODABLE_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": UNDECODABLE,
    "description": "A payload that could not be decoded into the type of its key, kept as it was.",
    "type": "object",
    "properties": {
        "type": {"type": "string", "description": "the type expected on the key ('' if none)"},
        "error": {"type": "string", "description": "why it did not decode"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "the bytes received"},
    },
    "required": ["type", "error", "data"],
    "additionalProperties": False,
}


class _Undecodable(msgspec.Struct):
    type: str
    error: str
    data: str  # base64


def schema_bytes(type_name: str) -> bytes:
    """The JSON Schema of a logged type (a message type, Undecodable or Foxglove's)."""
    if type_name == UNDECODABLE:
        return msgspec.json.encode(UNDECODABLE_SCHEMA)
    if type_name in FOXGLOVE_SCHEMAS:
        return msgspec.json.encode(FOXGLOVE_SCHEMAS[type_name])
    return (JSON_DIR / f"{type_name}.json").read_bytes()


class LogClock:
    """The log time of each message, on the run's own clock when it has one.

    ``mode`` ``"stamp"``: the run has its own clock (a simulation): a message whose stamp is
    not within a day of its receive time is logged at its stamp (publish time: the receive
    time); any other (a fault, stamped on the wall clock; an undecodable payload) at the
    newest run-clock stamp received so far (held until there is one). ``"receive"``: log time
    is the receive time, publish time the stamp (the field: every stamp on the shared wall
    clock). ``"auto"``: the first decoded message that is not a fault (nor a run request or
    answer, WALL_STAMPED) decides.
    """

    def __init__(self, mode: str = "auto"):
        if mode not in CLOCKS:
            raise ValueError(f"clock {mode!r}: one of {', '.join(CLOCKS)}")
        self.mode = mode
        self.now_ns: int | None = None  # the newest stamp of the run's clock (mode stamp)

    def decide(self, stamp_ns: int | None, receive_ns: int, is_fault: bool) -> None:
        if self.mode == "auto" and stamp_ns is not None and not is_fault:
            self.mode = "receive" if abs(stamp_ns - receive_ns) < WALL_CLOCK_WINDOW_NS else "stamp"

    def times(self, stamp_ns: int | None, receive_ns: int) -> tuple[int, int] | None:
        """(log time, publish time), or None while the log's clock is not known yet."""
        if self.mode == "receive":
            return receive_ns, receive_ns if stamp_ns is None else stamp_ns
        if stamp_ns is not None and abs(stamp_ns - receive_ns) >= WALL_CLOCK_WINDOW_NS:
            if self.now_ns is None or stamp_ns > self.now_ns:
                self.now_ns = stamp_ns
            return stamp_ns, receive_ns
        if self.now_ns is None:
            return None
        return self.now_ns, receive_ns


class _Guarded:
    """The file the Foxglove SDK writes into, keeping the first OSError of a write or flush.

    The SDK's writer (Rust) logs a failed write and fails every later one with an error of
    its own ("attempted another write after a write method failed"); the errno of the disk
    is only here. Its writes are whole buffers (a few per chunk), so this costs nothing per
    message."""

    def __init__(self, stream: BinaryIO):
        self.stream = stream
        self.error: OSError | None = None

    def _kept(self, method: str, *args):
        try:
            return getattr(self.stream, method)(*args)
        except OSError as exc:  # a seek or tell flushes a buffered stream: it fails like a write
            self.error = self.error or exc
            raise

    def write(self, data) -> int:
        return self._kept("write", data)

    def flush(self) -> None:
        self._kept("flush")

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._kept("seek", offset, whence)

    def tell(self) -> int:
        return self._kept("tell")


class LogWriter:
    """Writes bus payloads into one MCAP file: converts MessagePack to JSON per key type.

    The records are written by the Foxglove SDK's MCAP writer (Rust, foxglove-sdk), on a
    :class:`foxglove.Context` of this file alone (no other sink or channel mixes in).
    Not thread-safe: one writer thread owns it. ``stream`` is a binary file opened by the
    caller (left open by :meth:`finish`); ``run_metadata`` goes into the ``rover.run`` record.
    An OSError of the stream (a full disk, EIO) propagates (from a write, or from the next
    :meth:`tick` when the SDK only logged it): after one, the file holds the ``flushed``
    first messages (readable with :func:`recover`) and nothing more may be written to it.
    """

    def __init__(self, stream: BinaryIO, keys: Keys, run_metadata: dict[str, str] | None = None,
                 flush_interval_s: float = FLUSH_INTERVAL_S, chunk_size: int = CHUNK_SIZE,
                 max_channels: int = MAX_CHANNELS, clock: str = "auto", foxglove: bool = True):
        self.keys = keys
        self.flush_interval_s = flush_interval_s
        self.max_channels = max_channels
        self.written = 0  # messages written, undecodable included
        self.flushed = 0  # of those, the ones in the file at the last successful flush
        self.channel_overflow = 0  # messages not recorded: their key would be one channel too many
        self.undecodable: dict[str, int] = {}  # by error kind: decode, nonfinite, unknown_key
        self._stream = _Guarded(stream)
        self._context = fox.Context()
        options = fox_mcap.MCAPWriteOptions(profile=PROFILE, chunk_size=chunk_size,
                                            compression=COMPRESSION)
        self._writer = self._call(fox.open_mcap, self._stream, context=self._context,
                                  writer_options=options)
        # per key (and raw or not): (the channel's log, type name, decoder, message head), the
        # head: '{"header":<header_template>,' of its frame; (None, "", None, b"") for a key
        # no type is published on
        self._channels: dict[tuple[str, bool], tuple] = {}
        self._data: dict[str, tuple] = {}  # the same, by key, for the decoded channels
        self._json = msgspec.json.Encoder()
        self._heads: dict[str, bytes] = {}  # the message head of each wheel's F/T frame
        self._last_flush = time.monotonic()
        self.clock = LogClock(clock)
        self._pending: list[tuple] = []  # (log, data, stamp, receive time) until the clock is known
        self._foxglove = foxglove
        self._derived: dict[str, object] = {}
        self._views = TruthViews()
        self.add_metadata("rover.run", {
            "rover_id": keys.rover_id, "message_encoding": MESSAGE_ENCODING,
            "schema_encoding": SCHEMA_ENCODING, **(run_metadata or {})})

    def _call(self, fn, *args, **kwargs):
        """``fn(...)`` of the SDK; its failure raised as the stream's OSError (EIO if the
        SDK failed on its own)."""
        try:
            result = fn(*args, **kwargs)
        except RuntimeError as exc:
            raise self._failure(exc) from None
        if self._stream.error is not None:
            raise self._stream.error
        return result

    def _failure(self, exc: RuntimeError) -> OSError:
        return self._stream.error or OSError(errno.EIO, f"MCAP writer: {exc}")

    # -- channels --------------------------------------------------------------------------
    def _new_channel(self, topic: str, schema: str, metadata: dict[str, str]):
        channel = fox.Channel(topic, schema=fox.Schema(name=schema, encoding=SCHEMA_ENCODING,
                                                       data=schema_bytes(schema)),
                              message_encoding=MESSAGE_ENCODING, context=self._context, metadata=metadata)
        return channel.base.log

    def _channel(self, key: str, raw: bool) -> tuple | None:
        """(log, type name, decoder, message head) of ``key`` (its raw channel if ``raw``);
        None past the cap."""
        found = self._channels.get((key, raw))
        if found is None:
            if len(self._channels) >= self.max_channels:
                return None
            type_name = self.keys.message_type(key) or ""
            if not raw and not type_name:  # nothing decodes on this key: raw channel only
                found = self._channels[(key, raw)] = self._data[key] = (None, "", None, b"")
                return found
            log = self._new_channel(key + UNDECODABLE_SUFFIX if raw else key,
                                    UNDECODABLE if raw else type_name, {"key": key, "type": type_name})
            decoder = None if raw else checked_decoder(MESSAGE_TYPES[type_name])
            frame = FRAME_IDS.get(type_name, "")
            head = b"" if "{" in frame else logged_head(frame)  # per wheel: found per message
            found = self._channels[(key, raw)] = (log, type_name, decoder, head)
            if not raw:
                self._data[key] = found
        return found

    # -- writing ---------------------------------------------------------------------------
    def write(self, payload: bytes, key: str, log_time_ns: int) -> str | None:
        """Record one payload received on ``key`` at ``log_time_ns``.

        Returns None when it decoded, else the reason it was recorded as undecodable
        (``"<kind>: <detail>"``, kind one of decode, nonfinite, unknown_key), or
        ``"channel_overflow: ..."`` when it was not recorded at all (counted).
        """
        found = self._data.get(key) or self._channel(key, False)
        if found is None:
            return self._overflow()
        log, type_name, decoder, head = found
        error = None
        if decoder is None:
            error = "unknown_key: no message type is published on this key"
        else:
            try:
                message = decoder(payload)
            except msgspec.DecodeError as exc:
                error = "%s: %s" % rejection(exc, type_name)  # NaN and inf fail here too
            else:
                if not head:  # the frame of a wheel's F/T: ft_<wheel>
                    wheel = message.wheel
                    head = self._heads.get(wheel) or self._heads.setdefault(
                        wheel, logged_head(FRAME_IDS[type_name].format(wheel=wheel)))
                stamp = message.stamp_ns
                data = head % divmod(stamp, 1_000_000_000) + self._json.encode(message)[1:]
                if self.clock.mode == "auto":
                    self.clock.decide(stamp, log_time_ns, type_name in WALL_STAMPED)
                self._add(log, data, stamp, log_time_ns)
                if type_name == "Truth" and self._foxglove:
                    self._derive(message, log_time_ns)
        if error is not None:
            raw = self._channel(key, True)
            if raw is None:
                return self._overflow()
            kind = error.split(":", 1)[0]
            self.undecodable[kind] = self.undecodable.get(kind, 0) + 1
            wrapped = _Undecodable(type_name, error, base64.b64encode(payload).decode("ascii"))
            self._add(raw[0], self._json.encode(wrapped), None, log_time_ns)
        self.written += 1
        return error

    def _add(self, log, data: bytes, stamp_ns: int | None, receive_ns: int) -> None:
        """Add one message at its log time; held while the log's clock is not known."""
        times = self.clock.times(stamp_ns, receive_ns)
        if times is None or self._pending:
            self._pending.append((log, data, stamp_ns, receive_ns))
            self._release(force=len(self._pending) > MAX_PENDING)
            return
        try:
            log(data, times[0])  # the SDK sets publish time = log time
        except RuntimeError as exc:  # the SDK's writer failed before (the stream's error is kept)
            raise self._failure(exc) from None

    def _release(self, force: bool = False) -> None:
        """Write the held messages whose log time is known (all of them if ``force``: the
        ones still unknown at their receive time)."""
        while self._pending:
            log, data, stamp_ns, receive_ns = self._pending[0]
            times = self.clock.times(stamp_ns, receive_ns)
            if times is None:
                if not force:
                    return
                times = (receive_ns, receive_ns if stamp_ns is None else stamp_ns)
            self._pending.pop(0)
            self._call(log, data, times[0])

    # -- Foxglove's well-known schemas, derived from the truth ------------------------------
    def _derived_channel(self, name: str, schema: str):
        found = self._derived.get(name)
        if found is None:
            found = self._derived[name] = self._new_channel(
                f"{self.keys.root}/foxglove/{name}", schema, {DERIVED: self.keys.truth, "type": schema})
        return found

    def _derive(self, truth, receive_ns: int) -> None:
        """Foxglove's views of the truth (services/logger/views.py): its FrameTransform and,
        every second of its clock, the path so far."""
        for name, schema, data, _ in self._views.of(truth):
            self._add(self._derived.get(name) or self._derived_channel(name, schema), data,
                      truth.stamp_ns, receive_ns)

    # -- provenance ---------------------------------------------------------------------------
    def add_attachment(self, name: str, data: bytes, media_type: str = "text/plain",
                       create_time_ns: int = 0) -> None:
        """Attach a file (a config, a calibration) to the log."""
        self._call(self._writer.attach, create_time=create_time_ns, log_time=create_time_ns, name=name,
                   media_type=media_type, data=data)

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A metadata record (string values)."""
        self._call(self._writer.write_metadata, name, {k: str(v) for k, v in values.items()})

    def _overflow(self) -> str:
        self.channel_overflow += 1
        return f"{CHANNEL_OVERFLOW}: not recorded: the log has its {self.max_channels} channels"

    def tick(self, now: float | None = None) -> bool:
        """Close the chunk and flush the file if ``flush_interval_s`` has passed; True if it
        did. Raises the stream's OSError if a write failed since."""
        if self._stream.error is not None:
            raise self._stream.error
        now = time.monotonic() if now is None else now
        if now - self._last_flush < self.flush_interval_s:
            return False
        self.flush()
        self._last_flush = now
        return True

    def flush(self) -> None:
        """Put everything written so far into the file (a closed chunk, flushed to the OS)."""
        self._call(self._writer.flush)
        self.flushed = self.written - len(self._pending)

    def finish(self, stats: dict[str, int] | None = None) -> None:
        """Write the ``rover.logger`` counts, the index and the summary; flush the file."""
        self._release(force=True)
        counts = {"written": self.written, **{f"undecodable_{k}": v for k, v in self.undecodable.items()},
                  CHANNEL_OVERFLOW: self.channel_overflow, **(stats or {})}
        self.add_metadata("rover.logger", counts)
        self.add_metadata("rover.clock", {
            "log_time": "stamp" if self.clock.mode == "stamp" else "receive", "publish_time": "log_time"})
        self._call(self._writer.close)
        self._call(self._stream.flush)
        self.flushed = self.written


# -- reading -------------------------------------------------------------------------------
@dataclass(frozen=True)
class LogMessage:
    """One recorded message. ``message`` is the decoded Struct, None if it was undecodable
    (then ``raw`` holds the bytes received and ``error`` why); times in ns."""

    key: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    message: msgspec.Struct | None
    raw: bytes | None = None
    error: str | None = None

    def payload(self) -> bytes:
        """The MessagePack bytes to put back on the bus (the original bytes if undecodable)."""
        return self.raw if self.message is None else msgspec.msgpack.encode(self.message)


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh-style match of a concrete ``key``: ``*`` is one chunk, ``**`` any number
    (zero included); within a chunk, ``*`` and ``?`` match as in fnmatch."""
    return _match(pattern.split("/"), key.split("/"))


def _match(pat: list[str], parts: list[str]) -> bool:
    if not pat:
        return not parts
    if pat[0] == "**":
        return any(_match(pat[1:], parts[i:]) for i in range(len(parts) + 1))
    return bool(parts) and fnmatch.fnmatchcase(parts[0], pat[0]) and _match(pat[1:], parts[1:])


def _decoded(channel: Channel, message: Message, decoders: dict) -> LogMessage:
    key = channel.metadata.get("key", channel.topic)
    type_name = channel.metadata.get("type", "")
    if channel.topic.endswith(UNDECODABLE_SUFFIX):
        wrapped = msgspec.json.decode(message.data, type=_Undecodable)
        return LogMessage(key, wrapped.type, message.log_time, message.publish_time, None,
                          base64.b64decode(wrapped.data), wrapped.error)
    decoder = decoders.get(type_name)
    if decoder is None:
        decoder = decoders[type_name] = msgspec.json.Decoder(logged_type(MESSAGE_TYPES[type_name]))
    return LogMessage(key, type_name, message.log_time, message.publish_time,
                      to_message(decoder.decode(message.data), MESSAGE_TYPES[type_name]))


class LogError(ConfigError):
    """A log that cannot be read: missing, empty, not MCAP, truncated or damaged; the message
    names the file and, for a truncated one, the `rover log recover` that rewrites it."""


def read_log(path: str | Path, patterns: Iterable[str] | None = None) -> Iterator[LogMessage]:
    """The messages of a finished log in log-time order, optionally only on keys matching
    one of ``patterns``. A log that cannot be read raises :class:`LogError` (one line)."""
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such log file")
    if path.stat().st_size == 0:
        raise LogError(f"{path}: an empty file, not an MCAP log")
    patterns = list(patterns or [])
    decoders: dict[str, msgspec.json.Decoder] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                if DERIVED in channel.metadata:  # Foxglove's views of the truth, not bus messages
                    continue
                key = channel.metadata.get("key", channel.topic)
                if patterns and not any(key_matches(p, key) for p in patterns):
                    continue
                yield _decoded(channel, message, decoders)
    except (InvalidMagic, struct.error, UnicodeDecodeError):
        raise LogError(f"{path}: not an MCAP log") from None
    except (McapError, msgspec.DecodeError) as exc:  # a killed logger's file, a damaged one
        raise LogError(f"{path}: truncated or damaged MCAP log ({type(exc).__name__}: {exc}); "
                       f"`rover log recover {path} FIXED.mcap` rewrites what is readable") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror or exc}") from None


# -- recovering ----------------------------------------------------------------------------
@dataclass(frozen=True)
class RecoverResult:
    messages: int  # bus messages, as `rover log info` counts them
    channels: int
    truncated: bool  # the input ended before its footer (an unfinished or damaged file)
    reason: str  # why reading stopped, "" if it did not stop early
    derived: int = 0  # messages of the channels the logger derives (DERIVED), also rewritten


def recover(src: str | Path, dst: str | Path) -> RecoverResult:
    """Rewrite what is readable of ``src`` (e.g. the file of a killed logger) into a valid,
    indexed MCAP ``dst``: schemas, channels, messages and metadata, in file order. A missing
    ``src`` or one that is not MCAP raises :class:`LogError` before ``dst`` is created."""
    src = Path(src)
    try:
        with open(src, "rb") as f:
            magic = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise LogError(f"{src}: {'no such log file' if isinstance(exc, FileNotFoundError) else exc.strerror or exc}") from None
    if magic != MCAP_MAGIC:
        raise LogError(f"{src}: not an MCAP log")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    derived: set[int] = set()  # the input's ids of derived channels
    messages = derived_messages = 0
    truncated, reason = True, "no footer"
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        writer = Writer(fout, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=LIBRARY)
        records = StreamReader(fin).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                truncated, reason = False, ""
                break
            except Exception as exc:  # the torn end of the file: whatever mcap, struct or zstd raise
                reason = f"{type(exc).__name__}: {exc}"
                break
            if isinstance(record, Schema) and record.id not in schemas:
                schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel) and record.id not in channels:
                channels[record.id] = writer.register_channel(
                    record.topic, record.message_encoding, schemas.get(record.schema_id, 0),
                    record.metadata)
                if DERIVED in record.metadata:
                    derived.add(record.id)
            elif isinstance(record, Message) and record.channel_id in channels:
                writer.add_message(channels[record.channel_id], record.log_time, record.data,
                                   record.publish_time, record.sequence)
                if record.channel_id in derived:
                    derived_messages += 1
                else:
                    messages += 1
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, record.metadata)
            elif isinstance(record, Attachment):
                writer.add_attachment(record.create_time, record.log_time, record.name,
                                      record.media_type, record.data)
            elif isinstance(record, Footer):
                truncated, reason = False, ""
        writer.finish()
    return RecoverResult(messages, len(channels), truncated, reason, derived_messages)


def read_attachments(path: str | Path) -> dict[str, bytes]:
    """``{name: data}`` of the attachments of a finished log (its provenance files)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        return {a.name: a.data for a in reader.iter_attachments()}
