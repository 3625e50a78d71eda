"""The logger's MessagePack decode: msgspec's, with each string pattern checked once per value.

A message type's patterned strings (schemas.messages: a Wrench's ``wheel``, a command's or a
status's ``mode``) make msgspec run a regular expression on every message: 2 us of a
Wrench's 3.8 us decode on the bench machine (issue 28), and the logger decodes every message
on the bus. The values repeat (a rover has a few wheels and modes), so :func:`checked_decoder`
decodes with a twin type whose patterned top-level strings are plain ``str`` and checks a
value against the real type only the first time it is seen. It accepts exactly what
``msgspec.msgpack.Decoder(type_)`` accepts and raises its errors: a payload the twin rejects,
or one with a value not seen before, is decoded again by the real type, whose error (or
message) is the answer. No zenoh here.
"""

from __future__ import annotations

import operator
import typing
from typing import Callable

import msgspec

__all__ = ["checked_decoder", "MAX_SEEN"]

# Values (of a type's patterned fields together) remembered as valid: a rover's wheels and
# modes are a handful; chosen so that a publisher of endless distinct names cannot grow the
# set without bound (past it, a new value is checked by the real type every time: slower,
# never wrong).
MAX_SEEN = 1024


def _patterned(annotation) -> bool:
    return typing.get_origin(annotation) is typing.Annotated and any(
        isinstance(m, msgspec.Meta) and m.pattern is not None for m in annotation.__metadata__)


def checked_decoder(type_: type[msgspec.Struct]) -> Callable[[bytes], msgspec.Struct]:
    """``decode(payload)`` of ``type_``: msgspec's, the patterns of its top-level strings
    checked once per distinct value (the message returned is ``type_``'s or its twin's, a
    subclass with the same fields and JSON)."""
    strict = msgspec.msgpack.Decoder(type_).decode
    fields = [f.name for f in msgspec.structs.fields(type_) if _patterned(f.type)]
    if not fields:
        return strict
    twin = msgspec.defstruct(f"Checked{type_.__name__}", [(name, str) for name in fields],
                             bases=(type_,), kw_only=True)
    lenient = msgspec.msgpack.Decoder(twin).decode
    values = operator.attrgetter(*fields)  # the value (a tuple of them for several fields)
    valid: set = set()

    def decode(payload: bytes) -> msgspec.Struct:
        try:
            message = lenient(payload)
        except msgspec.DecodeError:
            return strict(payload)  # raises the real type's error
        seen = values(message)
        if seen not in valid:
            message = strict(payload)  # raises if a value breaks its pattern
            if len(valid) < MAX_SEEN:
                valid.add(seen)
        return message

    return decode
