"""JSON Schema files of the bus messages, generated from the msgspec Structs.

One file per message type of :data:`schemas.messages.MESSAGE_TYPES`, written to
``schemas/json/<Type>.json``. The root of each schema is the message object itself
(``"type": "object"``, what Foxglove requires of a ``jsonschema`` MCAP schema) and the
schemas follow the rules of Foxglove's and Lichtblick's parser (``parseJsonSchema`` of
@lichtblick/mcap-support, checked by :func:`parser_problems`): every property has a ``type``
(nested Structs are inlined, never ``$ref``; enums and constants carry the type of their
values), arrays have typed ``items``.

A schema describes the message as the logger writes it: the Struct's fields plus a
``header`` first, ``{"stamp": {"sec", "nsec"}, "frame_id"}`` (the message's ``stamp_ns``
split into seconds and nanoseconds, exact in a JSON reader, which holds numbers as doubles
and rounds a wall-clock stamp in ns to 256 ns; the frame of the data, REP-103). The header
is not part of the msgspec contract: it exists only in the log (:func:`logged_type` decodes
a logged message back into its Struct). Run::

    python -m schemas.jsonschema           # (re)write the files
    python -m schemas.jsonschema --check   # exit 1 if the files differ from the Structs
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import msgspec

from schemas.messages import MESSAGE_TYPES

__all__ = ["JSON_DIR", "DIALECT", "Time", "Header", "FRAME_IDS", "HEADER_SCHEMA", "TIME_SCHEMA",
           "FOXGLOVE_SCHEMAS", "schema_of", "inline", "parser_problems", "logged_type", "to_message", "header_json",
           "header_template", "logged_head", "frame_of", "logged_json",
           "schema_text", "schema_texts", "write", "drifted", "main"]

JSON_DIR = Path(__file__).resolve().parent / "json"
DIALECT = "https://json-schema.org/draft/2020-12/schema"


# -- the header the log adds: Foxglove's and Lichtblick's time, ROS's header --------------
class Time(msgspec.Struct, forbid_unknown_fields=True):
    """A time as the apps read it: seconds and nanoseconds (0 <= nsec < 1e9)."""

    sec: int
    nsec: int


class Header(msgspec.Struct, forbid_unknown_fields=True):
    """The ``header`` of a logged message: its stamp and the frame of its data."""

    stamp: Time
    frame_id: str


# The frame of each message's data (REP-103: x forward, y left, z up; REP-105 names):
# "world" is the plant's fixed frame (the start pose), "base_link" the rover's body,
# "ft_<wheel>" a wheel's force/torque sensor; "" for data with no frame.
FRAME_IDS: dict[str, str] = {
    "Imu": "base_link", "Wrench": "ft_{wheel}", "Truth": "world", "PrismPosition": "lane",
}

TIME_SCHEMA: dict = {
    "type": "object", "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nsec"],
}
HEADER_SCHEMA: dict = {
    "type": "object", "title": "Header",
    "description": "Added by the logger: stamp_ns as {sec, nsec} (exact in a JSON reader) and the frame of the data.",
    "properties": {"stamp": TIME_SCHEMA, "frame_id": {"type": "string"}},
    "required": ["stamp", "frame_id"],
}


def header_template(frame_id: str) -> bytes:
    """The JSON of a header of ``frame_id`` (a plain name: no quote or backslash) with ``%d``
    for its seconds and nanoseconds (a writer formats it once per message)."""
    return b'{"stamp":{"sec":%%d,"nsec":%%d},"frame_id":"%s"}' % frame_id.encode()


def header_json(stamp_ns: int, frame_id: str) -> bytes:
    """The JSON of a header (``frame_id`` is a plain name: no quote or backslash)."""
    return header_template(frame_id) % divmod(stamp_ns, 1_000_000_000)


def frame_of(message) -> str:
    """The frame of a message's data (:data:`FRAME_IDS`; ``ft_<wheel>`` for a Wrench)."""
    frame = FRAME_IDS.get(type(message).__name__, "")
    return frame.format(wheel=getattr(message, "wheel", "")) if "{" in frame else frame


def logged_head(frame_id: str) -> bytes:
    """The start of a logged message of ``frame_id``: its header (``%d`` for its seconds and
    nanoseconds) and a comma; the message's JSON without its opening brace follows (joined
    with ``+``: a ``%s`` of it costs more than the encoding, measured in issue 28)."""
    return b'{"header":' + header_template(frame_id) + b","


def logged_json(message, encoder: msgspec.json.Encoder) -> bytes:
    """The JSON of ``message`` as the log (and `rover foxglove`) carries it: a ``header``
    first (its stamp, its frame), then its fields."""
    return (logged_head(frame_of(message)) % divmod(message.stamp_ns, 1_000_000_000)
            + encoder.encode(message)[1:])


_LOGGED: dict[type, type] = {}


def logged_type(type_: type) -> type:
    """A Struct that decodes the logged JSON of ``type_`` (its fields plus an optional
    ``header``, so logs written before the header read too); ``to_message`` gives the
    message back."""
    found = _LOGGED.get(type_)
    if found is None:
        found = _LOGGED[type_] = msgspec.defstruct(
            f"Logged{type_.__name__}", [("header", Header | None, None)], bases=(type_,), kw_only=True)
    return found


def to_message(logged, type_: type):
    """The message of a decoded :func:`logged_type` value (the header dropped)."""
    return type_(**{f: getattr(logged, f) for f in type_.__struct_fields__})


# -- Foxglove's well-known schemas that the logger writes beside the messages --------------
_VEC3 = {"type": "object", "title": "foxglove.Vector3",
         "properties": {a: {"type": "number"} for a in "xyz"}, "required": list("xyz")}
_QUAT = {"type": "object", "title": "foxglove.Quaternion",
         "properties": {a: {"type": "number"} for a in "xyzw"}, "required": list("xyzw")}
FOXGLOVE_SCHEMAS: dict[str, dict] = {
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform", "type": "object",
        "description": "The pose of a child frame in a parent frame (Foxglove's well-known schema).",
        "properties": {"timestamp": TIME_SCHEMA, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC3, "rotation": _QUAT},
        "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
    },
    "foxglove.PosesInFrame": {
        "title": "foxglove.PosesInFrame", "type": "object",
        "description": "Poses in one frame (Foxglove's well-known schema): the path driven so far.",
        "properties": {"timestamp": TIME_SCHEMA, "frame_id": {"type": "string"},
                       "poses": {"type": "array", "items": {
                           "type": "object", "title": "foxglove.Pose",
                           "properties": {"position": _VEC3, "orientation": _QUAT},
                           "required": ["position", "orientation"]}}},
        "required": ["timestamp", "frame_id", "poses"],
    },
}


# -- generating ------------------------------------------------------------------------------
def _json_type(value) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if value is None:
        return "null"
    return "string"


def inline(node, defs: dict, seen: tuple[str, ...] = ()):
    """``node`` with every ``$ref`` into ``defs`` replaced by the definition, enums and
    constants typed, and ``anyOf [X, null]`` (an optional field) collapsed to X."""
    if isinstance(node, list):
        return [inline(n, defs, seen) for n in node]
    if not isinstance(node, dict):
        return node
    if "$ref" in node:
        name = node["$ref"].rsplit("/", 1)[-1]
        if name in seen:
            raise ValueError(f"recursive message type {name}: the apps' parser cannot take it")
        rest = {k: v for k, v in node.items() if k != "$ref"}
        return {**inline(defs[name], defs, seen + (name,)), **inline(rest, defs, seen)}
    out = {k: inline(v, defs, seen) for k, v in node.items()}
    alternatives = out.get("anyOf")
    if isinstance(alternatives, list):
        kept = [a for a in alternatives if a.get("type") != "null"]
        if len(kept) == 1 and len(kept) < len(alternatives):
            out.pop("anyOf")
            out = {**kept[0], **out}
    if "type" not in out:
        values = out["enum"] if "enum" in out else [out["const"]] if "const" in out else None
        if values:
            types = sorted({_json_type(v) for v in values})
            if types == ["integer", "number"]:
                types = ["number"]
            if len(types) == 1:
                out = {"type": types[0], **out}
    return out


def schema_of(type_: type) -> dict:
    """The JSON Schema of one message type as the logger writes it (a ``header`` first),
    rooted at the message object, with every nested Struct inlined."""
    generated = msgspec.json.schema(type_)
    defs = dict(generated.get("$defs", {}))
    root = inline(defs[type_.__name__], defs, (type_.__name__,))
    root["properties"] = {"header": HEADER_SCHEMA, **root["properties"]}
    root["required"] = ["header", *root.get("required", [])]
    return {"$schema": DIALECT, **root}


_SCALARS = ("boolean", "string", "number", "integer")


def parser_problems(schema: dict, path: str = "") -> list[str]:
    """What Foxglove's and Lichtblick's JSON Schema parser (``parseJsonSchema`` of
    @lichtblick/mcap-support) would refuse in ``schema``; [] when it parses. Its rules: an
    object has ``"type": "object"`` and ``properties``; every property has a ``type`` among
    boolean, string (``contentEncoding`` none or base64), number, integer, object, array (a
    ``oneOf`` only of numeric ``const`` alternatives); array items are typed the same way
    (strings without contentEncoding); ``$ref``, ``anyOf``, ``null`` and type lists are not
    understood."""
    where = path or "(root)"
    if schema.get("type") != "object":
        return [f"{where}: expected \"type\": \"object\", got {schema.get('type')!r}"]
    properties = schema.get("properties")
    if not isinstance(properties, dict):
        return [f"{where}: an object without properties"]
    problems = []
    for name, field in properties.items():
        at = f"{path}.{name}" if path else name
        if "$ref" in field:
            problems.append(f"{at}: a $ref (inline it)")
        if isinstance(field.get("oneOf"), list):
            if not all(isinstance(a.get("const"), (int, float)) and not isinstance(a.get("const"), bool)
                       for a in field["oneOf"]):
                problems.append(f"{at}: oneOf alternatives must have number values")
            continue
        kind = field.get("type")
        if kind in ("boolean", "number", "integer"):
            continue
        if kind == "string":
            if field.get("contentEncoding") not in (None, "base64"):
                problems.append(f"{at}: unsupported contentEncoding {field['contentEncoding']!r}")
        elif kind == "object":
            problems += parser_problems(field, at)
        elif kind == "array":
            items = field.get("items")
            item_kind = items.get("type") if isinstance(items, dict) else None
            if item_kind == "object":
                problems += parser_problems(items, at)
            elif item_kind == "string" and items.get("contentEncoding") is not None:
                problems.append(f"{at}: array items with a contentEncoding")
            elif item_kind not in _SCALARS:
                problems.append(f"{at}: unsupported type {item_kind!r} for array items")
        else:
            problems.append(f"{at}: unsupported type {kind!r}")
    return problems


def schema_text(type_: type) -> str:
    """The stable text of one schema file (2-space indent, keys in generation order, newline)."""
    return json.dumps(schema_of(type_), indent=2, ensure_ascii=False) + "\n"


def schema_texts() -> dict[str, str]:
    """``{type name: file text}`` for every message type."""
    return {name: schema_text(t) for name, t in MESSAGE_TYPES.items()}


def write(directory: Path = JSON_DIR) -> list[Path]:
    """Write every schema file into ``directory``; returns the paths written."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in schema_texts().items():
        path = directory / f"{name}.json"
        path.write_text(text, encoding="utf-8")
        paths.append(path)
    return paths


def drifted(directory: Path = JSON_DIR) -> list[str]:
    """Names of the files in ``directory`` that are missing, stale or not of any type."""
    expected = schema_texts()
    problems = []
    for name, text in expected.items():
        path = directory / f"{name}.json"
        if not path.exists():
            problems.append(f"{path.name}: missing")
        elif path.read_text(encoding="utf-8") != text:
            problems.append(f"{path.name}: differs from schemas.messages.{name}")
    for path in sorted(directory.glob("*.json")):
        if path.stem not in expected:
            problems.append(f"{path.name}: no such message type")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m schemas.jsonschema", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="do not write; exit 1 if the files drift")
    parser.add_argument("--dir", type=Path, default=JSON_DIR, help=f"output directory (default {JSON_DIR})")
    args = parser.parse_args(argv)
    if args.check:
        problems = drifted(args.dir)
        for problem in problems:
            print(problem, file=sys.stderr)
        if problems:
            print("run `python -m schemas.jsonschema` to regenerate", file=sys.stderr)
        return 1 if problems else 0
    for path in write(args.dir):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
