"""The bytes of one record, packed without building its maps (:func:`quadd.link.codec.encode`).

A record is the msgpack map ``{"v": 1, "topic": T, "stamp": S, "seq": Q, "fields": {k₁: v₁,
…}}``. A map's encoding is its header followed by its keys and values in turn, exactly what an
array of ``[k₁, v₁, k₂, v₂, …]`` holds after its own header. So :class:`RecordLayout` keeps,
per topic, the constant bytes (the outer map's header and keys, the topic, the fields map's
header) and a list of the field names with a free slot after each; a record is that list with
the message's values slid in (one slice assignment), packed once by msgpack as an array, and
spliced between the constant bytes. The result is byte for byte what msgpack gives for the
maps (``tests/test_link_codec.py`` checks it on every topic), at a fraction of the cost: no
dict of the fields and no record dict per message.

Pure; :meth:`RecordLayout.pack` takes the thread's packer (a packer is not thread-safe).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from typing import Any

import msgpack

_FLOAT64 = struct.Struct(">Bd")  # msgpack float 64: 0xcb, big-endian IEEE 754


def packed_int_len(v: int) -> int:
    """Bytes msgpack uses for the int ``v`` (the smallest of fixint, 8, 16, 32, 64 bits)."""
    if -32 <= v < 128:
        return 1
    if -128 <= v < 256:
        return 2
    if -32768 <= v < 65536:
        return 3
    if -(1 << 31) <= v < 1 << 32:
        return 5
    return 9


def _array_header_len(n: int) -> int:
    return 1 if n < 16 else 3 if n < 1 << 16 else 5


def _map_header(n: int) -> bytes:
    if n < 16:
        return bytes((0x80 | n,))
    if n < 1 << 16:
        return b"\xde" + n.to_bytes(2, "big")
    return b"\xdf" + n.to_bytes(4, "big")


class RecordLayout:
    """How the records of one topic are laid out (see the module docstring).

    Args:
        version: the schema version (``v``); topic: the record's topic.
        names: the message's field names in record order (``stamp`` and ``seq`` excluded).
        values: the message → its field values as a tuple in ``names`` order.
        convert: indices into ``names`` of the fields whose values go through ``fix`` first
            (dict fields, whose keys must become strings); fix: that conversion.
    """

    def __init__(self, version: int, topic: str, names: Sequence[str],
                 values: Callable[[Any], tuple[Any, ...]], convert: Sequence[int],
                 fix: Callable[[Any], Any]) -> None:
        pack = msgpack.Packer(use_bin_type=True).pack
        self._head = (b"\x85" + pack("v") + pack(version) + pack("topic") + pack(topic)
                      + pack("stamp"))
        self._seq_key = pack("seq")
        self._fields_head = pack("fields") + _map_header(len(names))
        self._template: list[Any] = [0]
        for name in names:
            self._template += [name, None]
        self._array_head = _array_header_len(len(self._template))
        self._values = values
        self._convert = tuple(2 + 2 * i for i in convert)
        self._fix = fix

    def pack(self, packer: msgpack.Packer, stamp: float, seq: int, msg: Any) -> bytes:
        """The record of ``msg`` (stamp [s] and seq given as float and int)."""
        items = self._template.copy()
        items[0] = seq
        items[2::2] = self._values(msg)
        for i in self._convert:
            items[i] = self._fix(items[i])
        body = memoryview(packer.pack(items))
        split = self._array_head + packed_int_len(seq)
        return b"".join((self._head, _FLOAT64.pack(0xCB, stamp), self._seq_key,
                         body[self._array_head:split], self._fields_head, body[split:]))
