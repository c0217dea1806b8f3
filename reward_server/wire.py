"""Column-wise protobuf encoding of many small messages at once (NumPy, no per-field Python).

A ScoreResponse for a 4,096-item sweep holds 4,096 ScoreResults with four
sub-messages each; building them as Python message objects costs ~12 us per item,
as much as a tenth of the whole evaluation (a ScoreRequest ~4 us per item). Almost
every field of those messages is a scalar, so the scalar fields of all rows are laid
out column by column with NumPy (``scalar_rows``, ``embedded``), each row's body is
joined from its slices and its few strings (``row_bytes``, ``string_field``), the
bodies are framed as a repeated field (``repeated``), and the message is parsed back
once (``FromString`` runs in C).

Encoding choices, all valid protobuf wire format and decoding to the same field
values as the message-object path: every scalar field is written, zeros included
(proto3 omits them; a parser does not care), and an integer column is written
with one varint width for all rows (the widest value's; shorter values get
redundant continuation bytes, which parsers accept). NaN, infinities and -0.0
keep their IEEE bits.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import numpy as np
from google.protobuf import descriptor as _desc

_T = _desc.FieldDescriptor
_VARINT, _FIXED64, _LEN = 0, 1, 2
_SCALAR = frozenset({_T.TYPE_DOUBLE, _T.TYPE_BOOL, _T.TYPE_INT64, _T.TYPE_INT32,
                     _T.TYPE_UINT64, _T.TYPE_UINT32, _T.TYPE_ENUM})


_ONE_BYTE = tuple(bytes((v,)) for v in range(0x80))


def varint(value: int) -> bytes:
    """Minimal varint of a non-negative int (negative ints as their 64-bit two's complement)."""
    if 0 <= value < 0x80:  # most lengths and tags: one byte
        return _ONE_BYTE[value]
    value &= (1 << 64) - 1
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


@functools.cache
def _tag(number: int, wire_type: int) -> bytes:
    # Cached: a small request or reply writes dozens of tags, and at 16 rows the
    # per-call Python work, not the NumPy work, is what encoding costs.
    return varint((number << 3) | wire_type)


def _prefixed(tag: bytes, body: np.ndarray) -> np.ndarray:
    """``tag`` in front of every row of ``body`` [n, w] (uint8)."""
    k = len(tag)
    out = np.empty((body.shape[0], k + body.shape[1]), np.uint8)
    out[:, :k] = np.frombuffer(tag, np.uint8)
    out[:, k:] = body
    return out


def _varint_columns(values: np.ndarray) -> np.ndarray:
    """[n] integers -> [n, w] varints of one common width w (the widest value's)."""
    v = values.astype(np.int64).view(np.uint64)
    width = 1
    while width < 10 and np.any(v >> np.uint64(7 * width)):
        width += 1
    shifts = np.arange(width, dtype=np.uint64) * np.uint64(7)
    groups = ((v[:, None] >> shifts[None, :]) & np.uint64(0x7F)).astype(np.uint8)
    groups[:, :-1] |= 0x80
    return groups


def scalar_rows(descriptor: _desc.Descriptor, columns: Mapping[str, np.ndarray], n: int,
                names: Sequence[str] | None = None) -> np.ndarray:
    """The scalar fields ``names`` (default: all fields) of ``n`` messages of type
    ``descriptor``, encoded: [n, width] uint8. ``columns`` maps each name to [n] values.
    """
    parts = []
    fields = descriptor.fields if names is None else [descriptor.fields_by_name[k] for k in names]
    for f in fields:
        if f.type not in _SCALAR:
            raise TypeError(f"{descriptor.full_name}.{f.name}: not a scalar field")
        col = np.asarray(columns[f.name]).reshape(n)
        if f.type == _T.TYPE_DOUBLE:
            parts.append(_prefixed(_tag(f.number, _FIXED64),
                                   col.astype("<f8").view(np.uint8).reshape(n, 8)))
        elif f.type == _T.TYPE_BOOL:
            parts.append(_prefixed(_tag(f.number, _VARINT), col.astype(bool).astype(np.uint8)[:, None]))
        else:
            parts.append(_prefixed(_tag(f.number, _VARINT), _varint_columns(col)))
    if not parts:
        return np.zeros((n, 0), np.uint8)
    return np.concatenate(parts, axis=1)


def embedded(number: int, rows: np.ndarray) -> np.ndarray:
    """Rows of message bodies as the length-delimited field ``number`` of a parent."""
    return _prefixed(_tag(number, _LEN) + varint(rows.shape[1]), rows)


def string_field(number: int, text: str) -> bytes:
    """One encoded string field (empty for "", as proto3 writes it)."""
    if not text:
        return b""
    return length_delimited(number, text.encode("utf-8"))


def length_delimited(number: int, body: bytes) -> bytes:
    """One length-delimited field ``number`` (a string, bytes or sub-message body)."""
    return _tag(number, _LEN) + varint(len(body)) + body


def row_bytes(table: np.ndarray, present: np.ndarray | None = None) -> list[bytes]:
    """The rows of a [n, w] uint8 table as bytes objects (b"" where ``present`` is False)."""
    n, w = table.shape
    flat = np.ascontiguousarray(table).tobytes()
    rows = [flat[i * w:(i + 1) * w] for i in range(n)]
    if present is not None:
        rows = [r if keep else b"" for r, keep in zip(rows, np.asarray(present, bool).tolist())]
    return rows


def repeated(number: int, bodies: Sequence[bytes]) -> bytes:
    """The repeated length-delimited field ``number`` holding ``bodies`` in order.

    (A loop joining per-row slices: measured faster than scattering the bytes of
    ragged rows into place with NumPy index arrays.)
    """
    tag = _tag(number, _LEN)
    heads: dict[int, bytes] = {}
    out = []
    for body in bodies:
        head = heads.get(len(body))
        if head is None:
            head = heads[len(body)] = tag + varint(len(body))
        out.append(head)
        out.append(body)
    return b"".join(out)
