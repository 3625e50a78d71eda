"""The logger's decode (services/logger/decode.py) accepts and rejects exactly what msgspec's
decoder of the message type does, errors included, whatever it has seen before."""

from __future__ import annotations

import io

import msgspec
import pytest

from schemas.keys import Keys
from schemas.messages import MESSAGE_TYPES, ControllerStatus, Wrench, rejection
from services.logger.decode import MAX_SEEN, checked_decoder
from services.logger.mcaplog import LogWriter, read_log
from tests.test_logger_support import sample_stream

KEYS = Keys()
ENC = msgspec.msgpack.Encoder()


def _outcome(decode, payload: bytes):
    """The message's fields, or the fault (code, reason) its rejection gives."""
    try:
        return msgspec.structs.asdict(decode(payload))
    except msgspec.DecodeError as exc:
        return rejection(exc, "T")


def _payloads() -> list[tuple[str, bytes]]:
    """Real messages of a run, then the same with patterned strings broken, NaN, an unknown
    field, a missing one, bad MessagePack, and the good ones again (after the bad)."""
    good = [(KEYS.message_type(k), ENC.encode(m)) for k, m in sample_stream(3)]
    bad = []
    for type_name, payload in good:
        fields = msgspec.msgpack.decode(payload)
        for name in ("wheel", "mode"):
            if name in fields:
                for value in ("Front_left", "x" * 40, "", "a-b", 7, "fr\u00e9"):
                    bad.append((type_name, ENC.encode({**fields, name: value})))
        bad.append((type_name, ENC.encode({**fields, "stamp_ns": -1})))
        bad.append((type_name, ENC.encode({**fields, "extra": 1})))
        bad.append((type_name, ENC.encode({k: v for k, v in fields.items() if k != "seq"})))
        bad.append((type_name, payload[:-3]))
        if "fx" in fields:
            bad.append((type_name, ENC.encode({**fields, "fx": float("nan"), "wheel": "BAD"})))
    return good + bad + good


def test_checked_decoder_agrees_with_msgspec_on_every_payload():
    decoders = {t: (checked_decoder(MESSAGE_TYPES[t]), msgspec.msgpack.Decoder(MESSAGE_TYPES[t]).decode)
                for t in {t for t, _ in _payloads()}}
    for type_name, payload in _payloads():
        checked, strict = decoders[type_name]
        assert _outcome(checked, payload) == _outcome(strict, payload), (type_name, payload)


def test_a_value_seen_valid_does_not_let_an_invalid_one_through():
    decode = checked_decoder(Wrench)
    good = Wrench(stamp_ns=1, seq=0, wheel="front_left", fx=1.0, fy=0.0, fz=0.0, tx=0.0, ty=0.0, tz=0.0)
    assert decode(ENC.encode(good)) == good
    for wheel in ("front_left!", "FRONT_LEFT", "front_left" * 2):
        with pytest.raises(msgspec.DecodeError, match="regex"):
            decode(ENC.encode(msgspec.structs.replace(good, wheel=wheel)))


def test_past_the_cap_new_values_are_still_checked():
    decode = checked_decoder(ControllerStatus)
    status = next(m for k, m in sample_stream(1) if isinstance(m, ControllerStatus))
    for i in range(MAX_SEEN + 5):
        assert decode(ENC.encode(msgspec.structs.replace(status, mode=f"m{i}"))).mode == f"m{i}"
    with pytest.raises(msgspec.DecodeError):
        decode(ENC.encode(msgspec.structs.replace(status, mode="Not-A-Mode")))


def test_writer_records_a_bad_wheel_raw_after_good_ones(tmp_path):
    """Through the writer: a Wrench whose wheel breaks the pattern, after the same key's good
    ones, is recorded raw and counted as ``decode``; the good ones read back."""
    good = [(k, m) for k, m in sample_stream(4) if isinstance(m, Wrench)]
    key, first = good[0]
    path = tmp_path / "w.mcap"
    with open(path, "wb") as f:
        w = LogWriter(f, KEYS)
        for k, m in good:
            assert w.write(ENC.encode(m), k, m.stamp_ns + 1) is None
        error = w.write(ENC.encode(msgspec.structs.replace(first, wheel="Bad Wheel")), key, 99)
        w.finish()
    assert error.startswith("decode: Wrench: Expected `str` matching regex")
    assert w.undecodable == {"decode": 1}
    back = list(read_log(path))
    assert [m.message for m in back if m.message is not None] == [m for _, m in good]
    assert [m.error for m in back if m.message is None] == [error]
