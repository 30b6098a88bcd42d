"""One msgpack record per bus message: the telemetry stream and the flight log.

A record is a msgpack map (see ``docs/telemetry.md``)::

    {"v": 1, "topic": "state.pose", "stamp": 12.34, "seq": 17, "fields": {"x_m": 1.0, …}}

* ``v`` — schema version (:data:`SCHEMA_VERSION`); a record of another version is refused.
* ``stamp`` [s] and ``seq`` — the message's own, as on the bus.
* ``fields`` — every other dataclass field by name: floats as float64, ints, bools, strings,
  None as nil, tuples as arrays, dicts as maps, and numpy arrays as a map
  ``{"dtype": "<f4", "shape": [1081], "data": <raw bytes, C order>}``.

Encoding and decoding are generic over the dataclasses of :data:`quadd.topics.TOPICS`, driven by
the dataclass's type hints, and pure (no I/O, no clock). Decoding validates every field against
its declared type (array dtype kind, shape rank, byte count), then the message against its
type's rules (:mod:`quadd.link.validate`: array shapes, finite numbers, ranges), and raises
:class:`CodecError` — and only that — for anything else, so a caller can count and drop a bad
record before it reaches a bus.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import threading
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any

import msgpack
import numpy as np

from quadd.link.packing import RecordLayout
from quadd.link.validate import check_message
from quadd.msg.base import Message
from quadd.topics import TOPICS

SCHEMA_VERSION = 1
#: Reserved topic of the flight log's first record: the effective configuration table.
CONFIG_TOPIC = "_config"
#: Largest record accepted by :func:`decode`: a 1081-beam scan with intensities is ≈ 20 kB; a
#: larger input is garbage or an attack, and msgpack would allocate for it.
MAX_RECORD_BYTES = 1 << 20
#: Largest array accepted (elements): 1 MiB of float64, far above any scan or particle set.
MAX_ARRAY_ELEMENTS = 1 << 17
#: Array dtype kinds a message may carry: bool, signed/unsigned int, float.
_ARRAY_KINDS = frozenset("biuf")
_META_KEYS = frozenset(("v", "topic", "stamp", "seq", "fields"))
_ARRAY_KEYS = frozenset(("dtype", "shape", "data"))


class CodecError(ValueError):
    """A record that is not valid msgpack, not of this schema, or does not fit its dataclass."""


# -- encoding -------------------------------------------------------------------------------------
def _enc_value(v: Any) -> Any:
    """A field value as msgpack-able plain data (type-directed where it matters)."""
    if isinstance(v, np.ndarray):
        a = np.ascontiguousarray(v)
        return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(v, bool) or v is None or isinstance(v, (int, str, bytes)):
        return v
    if isinstance(v, (float, np.floating)):
        return float(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, (tuple, list)):
        return [_enc_value(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _enc_value(x) for k, x in v.items()}
    raise CodecError(f"cannot encode a {type(v).__name__}")


def _fields_of(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls) if f.name not in ("stamp", "seq"))


def encode_fields(msg: Message) -> dict[str, Any]:
    """The message's fields other than ``stamp``/``seq`` as plain msgpack-able data."""
    return {name: _enc_value(getattr(msg, name)) for name in _schema(type(msg)).names}


def encode(topic: str, msg: Message, keep: bool = False) -> bytes:
    """The msgpack record of ``msg`` published on ``topic``.

    With ``keep`` the record is also kept (see :data:`_kept`) for the next encoding of the
    same message object on the same topic, which returns it and forgets it: the telemetry
    encodes a message as it is published, and the flight log encodes the same message later
    in its batch. The bytes are those of the record map of :func:`encode_fields`' plain data,
    but msgpack walks the fields itself (floats, ints, bools, strings, None, tuples are its own
    types) and calls :func:`_enc_value` only for what it cannot pack — numpy arrays and
    scalars — and for the dict fields (whose keys :func:`_enc_value` makes strings), and the
    maps are never built (:class:`~quadd.link.packing.RecordLayout`): the flight log encodes
    every message on the bus.

    Raises:
        CodecError: ``topic`` is not declared, ``msg`` is not the topic's type, or a field
            holds a value of no supported type.
    """
    kept = _kept.pop(id(msg), None) if _kept else None
    if kept is not None and kept[0] is msg and kept[1] == topic:
        return kept[2]
    declared = TOPICS.get(topic)
    if declared is None:
        raise CodecError(f"undeclared topic {topic!r}")
    if type(msg) is not declared:
        raise CodecError(f"topic {topic!r} carries {declared.__name__}, not {type(msg).__name__}")
    layout = _LAYOUTS.get(topic)
    if layout is None:
        s = _schema(declared)
        layout = _LAYOUTS[topic] = RecordLayout(
            SCHEMA_VERSION, topic, s.names, s.values,
            [s.names.index(name) for name in s.mappings], _enc_value)
    data = layout.pack(_packer(), float(msg.stamp), int(msg.seq), msg)
    if keep:
        _kept[id(msg)] = (msg, topic, data)
        if len(_kept) > KEPT_MAX:
            del _kept[next(iter(_kept))]
    return data


_packers = threading.local()
#: Each topic's record layout, made at its first encoding.
_LAYOUTS: dict[str, RecordLayout] = {}


def _packer() -> msgpack.Packer:
    """This thread's msgpack packer for records (``msgpack.packb`` builds a new one for every
    call, about half of a small record's packing time; a packer is not thread-safe)."""
    p: msgpack.Packer | None = getattr(_packers, "packer", None)
    if p is None:
        p = _packers.packer = msgpack.Packer(use_bin_type=True, default=_enc_value,
                                             autoreset=True)
    return p


#: Records :func:`encode` made with ``keep``, by the message's ``id`` (the message is held, so
#: the id stays its own), oldest first; taken out by the next encoding of the same message
#: (messages are immutable, so it gets the same bytes). On the event loop's thread only.
_kept: dict[int, tuple[Message, str, bytes]] = {}
#: Records kept at most: the telemetry's messages of several flight-log flush periods (≈ 15 per
#: 0.25 s at the default rates); past it the oldest is forgotten (it is encoded again). A
#: message the flight log's batch encoded before the telemetry's sender did (published just
#: before a flush began) leaves a record nobody takes: this bound is what frees it.
KEPT_MAX = 128


def encode_config(table: Mapping[str, Any], stamp: float) -> bytes:
    """The flight log's first record: ``fields`` is the effective configuration table."""
    record = {"v": SCHEMA_VERSION, "topic": CONFIG_TOPIC, "stamp": float(stamp), "seq": 0,
              "fields": _enc_value(table)}
    data: bytes = msgpack.packb(record, use_bin_type=True)
    return data


# -- decoding -------------------------------------------------------------------------------------
Checker = Callable[[str, Any], Any]


def _check_float(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CodecError(f"{key}: expected a number, got {type(v).__name__}")
    return float(v)


def _check_int(key: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise CodecError(f"{key}: expected an integer, got {type(v).__name__}")
    return v


def _check_simple(tp: type) -> Checker:
    def check(key: str, v: Any) -> Any:
        if type(v) is not tp:
            raise CodecError(f"{key}: expected {tp.__name__}, got {type(v).__name__}")
        return v
    return check


#: The dtypes of arrays decoded so far, by type string (only allowed ones are kept).
_DTYPES: dict[str, np.dtype[Any]] = {}


def _array_dtype(key: str, dt: str) -> np.dtype[Any]:
    dtype = _DTYPES.get(dt)
    if dtype is not None:
        return dtype
    try:
        dtype = np.dtype(dt)
    except Exception:  # numpy parses type strings with several error types
        raise CodecError(f"{key}: unknown dtype {dt!r}") from None
    if dtype.kind not in _ARRAY_KINDS or dtype.str != dt:
        raise CodecError(f"{key}: dtype {dt!r} not allowed")
    if len(_DTYPES) < 64:
        _DTYPES[dt] = dtype
    return dtype


def _check_array(key: str, v: Any) -> np.ndarray:
    if not isinstance(v, dict) or v.keys() != _ARRAY_KEYS:
        raise CodecError(f"{key}: expected an array map {{dtype, shape, data}}")
    dt, shape, data = v["dtype"], v["shape"], v["data"]
    if not isinstance(dt, str) or not isinstance(data, bytes) or not isinstance(shape, list):
        raise CodecError(f"{key}: array map with wrong member types")
    dtype = _array_dtype(key, dt)
    if len(shape) > 4 or not all(type(n) is int and 0 <= n <= MAX_ARRAY_ELEMENTS
                                 for n in shape):
        raise CodecError(f"{key}: bad shape {shape!r}")
    n = math.prod(shape)
    if n > MAX_ARRAY_ELEMENTS:
        raise CodecError(f"{key}: array of {n} elements exceeds {MAX_ARRAY_ELEMENTS}")
    if len(data) != n * dtype.itemsize:
        raise CodecError(f"{key}: {len(data)} bytes for shape {shape} of {dt}")
    a = np.frombuffer(data, dtype=dtype).reshape(shape)
    return a  # read-only view: messages are immutable


def _checker(tp: Any) -> Checker:
    """A validating converter for declared type ``tp`` (msgpack value → field value)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [_checker(a) for a in args if a is not type(None)]
        nullable = type(None) in args
        if len(inner) != 1:
            raise TypeError(f"unsupported union {tp}")
        one = inner[0]

        def check_opt(key: str, v: Any) -> Any:
            if v is None and nullable:
                return None
            return one(key, v)
        return check_opt
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            each = _checker(args[0])

            def check_var(key: str, v: Any) -> tuple[Any, ...]:
                if not isinstance(v, list):
                    raise CodecError(f"{key}: expected an array")
                return tuple(each(f"{key}[{i}]", x) for i, x in enumerate(v))
            return check_var
        elems = [_checker(a) for a in args]

        def check_fixed(key: str, v: Any) -> tuple[Any, ...]:
            if not isinstance(v, list) or len(v) != len(elems):
                raise CodecError(f"{key}: expected an array of {len(elems)}")
            return tuple(c(f"{key}[{i}]", x) for i, (c, x) in enumerate(zip(elems, v,
                                                                            strict=True)))
        return check_fixed
    if origin is dict:
        val = _checker(args[1])

        def check_dict(key: str, v: Any) -> dict[str, Any]:
            if not isinstance(v, dict) or not all(isinstance(k, str) for k in v):
                raise CodecError(f"{key}: expected a map with string keys")
            return {k: val(f"{key}.{k}", x) for k, x in v.items()}
        return check_dict
    if tp is np.ndarray:
        return _check_array
    if tp is float:
        return _check_float
    if tp is int:
        return _check_int
    if tp in (bool, str):
        return _check_simple(tp)
    raise TypeError(f"unsupported message field type {tp!r}")


@dataclasses.dataclass(frozen=True)
class _Schema:
    names: tuple[str, ...]
    checkers: dict[str, Checker]
    required: frozenset[str]
    #: the fields' values as a tuple in ``names`` order (an ``attrgetter``; a 1-tuple too)
    values: Callable[[Any], tuple[Any, ...]]
    #: the dict-typed fields (their keys go through :func:`_enc_value`)
    mappings: tuple[str, ...]


_SCHEMAS: dict[type, _Schema] = {}


def _schema(cls: type) -> _Schema:
    s = _SCHEMAS.get(cls)
    if s is None:
        hints = typing.get_type_hints(cls)
        names = _fields_of(cls)
        required = frozenset(
            f.name for f in dataclasses.fields(cls) if f.name in names
            and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
        getter = operator.attrgetter(*names) if names else (lambda msg: ())
        values = getter if len(names) != 1 else (lambda msg: (getter(msg),))
        mappings = tuple(n for n in names if typing.get_origin(hints[n]) in (dict, Mapping))
        s = _Schema(names, {n: _checker(hints[n]) for n in names}, required, values, mappings)
        _SCHEMAS[cls] = s
    return s


def unpack(data: bytes) -> dict[str, Any]:
    """The raw record map of ``data`` with its envelope checked (version, topic, stamp, seq).

    Raises:
        CodecError: not one msgpack map of this schema version.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError("expected bytes")
    if len(data) > MAX_RECORD_BYTES:
        raise CodecError(f"record of {len(data)} bytes exceeds {MAX_RECORD_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise CodecError(f"not msgpack: {type(exc).__name__}") from None
    check_envelope(obj)
    record: dict[str, Any] = obj  # (a map: check_envelope made sure)
    return record


def check_envelope(obj: Any) -> None:
    """Raise :class:`CodecError` unless ``obj`` is a record map of this schema version."""
    if not isinstance(obj, dict):
        raise CodecError("record is not a map")
    if obj.keys() != _META_KEYS:
        raise CodecError(f"record keys {sorted(map(str, obj))} are not {sorted(_META_KEYS)}")
    if obj["v"] != SCHEMA_VERSION or type(obj["v"]) is not int:
        raise CodecError(f"schema version {obj['v']!r} (this reader knows {SCHEMA_VERSION})")
    if not isinstance(obj["topic"], str):
        raise CodecError("topic is not a string")
    _check_float("stamp", obj["stamp"])
    _check_int("seq", obj["seq"])
    if not isinstance(obj["fields"], dict):
        raise CodecError("fields is not a map")


def decode_record(obj: dict[str, Any]) -> tuple[str, Message]:
    """The (topic, message) of an already unpacked, envelope-checked record map.

    Raises:
        CodecError: unknown topic, missing or unknown field, or a field of the wrong type.
    """
    topic = obj["topic"]
    cls = TOPICS.get(topic)
    if cls is None:
        raise CodecError(f"unknown topic {topic!r}")
    schema = _schema(cls)
    fields = obj["fields"]
    unknown = [k for k in fields if k not in schema.checkers]
    if unknown:
        raise CodecError(f"{topic}: unknown fields {unknown}")
    missing = schema.required.difference(fields)
    if missing:
        raise CodecError(f"{topic}: missing fields {sorted(missing)}")
    checkers = schema.checkers
    try:  # (the checkers name the field; the topic is added here, only for an error)
        kwargs = {k: checkers[k](k, v) for k, v in fields.items()}
    except CodecError as exc:
        raise CodecError(f"{topic}.{exc}") from None
    try:
        msg = cls(stamp=_check_float("stamp", obj["stamp"]), seq=_check_int("seq", obj["seq"]),
                  **kwargs)
        check_message(msg)
    except (TypeError, ValueError) as exc:
        raise CodecError(f"{topic}: {exc}") from None
    return topic, msg


def decode(data: bytes) -> tuple[str, Message]:
    """The (topic, message) of one record.

    Raises:
        CodecError: for any input that is not a valid record (never another exception).
    """
    return decode_unpacked(unpack(data))


def decode_unpacked(obj: dict[str, Any]) -> tuple[str, Message]:
    """:func:`decode` of a record :func:`unpack` gave (which a caller may look into first).

    Raises:
        CodecError: a configuration record, or see :func:`decode_record`.
    """
    if obj["topic"] == CONFIG_TOPIC:
        raise CodecError("a configuration record, not a message")
    return decode_record(obj)
