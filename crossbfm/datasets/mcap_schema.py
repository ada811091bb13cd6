"""Protobuf message types declared in Python, and a fast encoder for per-frame numeric records.

:class:`MessageType` builds its ``FileDescriptorProto`` with ``google.protobuf.descriptor_pb2``
(no ``protoc``), gives the serialized ``FileDescriptorSet`` that :mod:`crossbfm.datasets.mcap_io`
stores in each channel's schema record, a message class, and the equivalent ``.proto`` text.
:func:`encode_table` writes the wire bytes of many numeric messages straight from numpy columns
(byte-identical to protobuf's deterministic serializer, with no Python work per message).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

SCALAR_KINDS = ("double", "float", "int64", "int32", "uint32", "uint64", "bool", "string", "bytes")


@dataclass(frozen=True)
class Field:
    """One protobuf field: ``kind`` is a proto3 scalar type; ``repeated`` makes it an array."""

    name: str
    kind: str
    repeated: bool = False
    doc: str = ""

    def __post_init__(self) -> None:
        if self.kind not in SCALAR_KINDS:
            raise ValueError(f"field {self.name!r}: kind {self.kind!r} not in {SCALAR_KINDS}")


@dataclass(frozen=True)
class MessageType:
    """A protobuf message type declared in Python (``full_name`` like ``crossbfm.HumanFrame``)."""

    full_name: str
    fields: tuple[Field, ...]
    doc: str = ""

    @property
    def package(self) -> str:
        return self.full_name.rpartition(".")[0]

    @property
    def short_name(self) -> str:
        return self.full_name.rpartition(".")[2]

    @cached_property
    def file_descriptor(self) -> Any:
        from google.protobuf import descriptor_pb2

        kinds = descriptor_pb2.FieldDescriptorProto
        proto = descriptor_pb2.FileDescriptorProto(
            name=f"{self.full_name.replace('.', '/')}.proto", package=self.package, syntax="proto3"
        )
        message = proto.message_type.add(name=self.short_name)
        for number, f in enumerate(self.fields, start=1):
            message.field.add(
                name=f.name,
                number=number,
                type=getattr(kinds, f"TYPE_{f.kind.upper()}"),
                label=kinds.LABEL_REPEATED if f.repeated else kinds.LABEL_OPTIONAL,
            )
        return proto

    @cached_property
    def schema_bytes(self) -> bytes:
        """Serialized ``FileDescriptorSet``: the MCAP schema record's data."""
        from google.protobuf import descriptor_pb2

        descriptor_set = descriptor_pb2.FileDescriptorSet(file=[self.file_descriptor])
        return descriptor_set.SerializeToString(deterministic=True)

    @cached_property
    def message_class(self) -> type:
        from google.protobuf import descriptor_pool, message_factory

        pool = descriptor_pool.DescriptorPool()
        pool.Add(self.file_descriptor)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(self.full_name))

    def make(self, **values: Any) -> Any:
        """A message instance; repeated fields accept any sequence or numpy array."""
        message = self.message_class()
        for f in self.fields:
            if f.name not in values:
                continue
            value = values[f.name]
            if f.repeated:
                getattr(message, f.name).extend(np.asarray(value).reshape(-1).tolist())
            else:
                setattr(message, f.name, value.item() if isinstance(value, np.generic) else value)
        unknown = set(values) - {f.name for f in self.fields}
        if unknown:
            raise ValueError(
                f"{self.full_name} has no fields {sorted(unknown)}; fields: {[f.name for f in self.fields]}"
            )
        return message

    def proto_text(self) -> str:
        """The equivalent ``.proto`` source."""
        lines = ['syntax = "proto3";', "", f"package {self.package};", ""]
        lines += [f"// {line}" for line in self.doc.splitlines()]
        lines.append(f"message {self.short_name} {{")
        for number, f in enumerate(self.fields, start=1):
            comment = f"  // {f.doc}" if f.doc else ""
            lines.append(f"  {'repeated ' if f.repeated else ''}{f.kind} {f.name} = {number};{comment}")
        lines.append("}")
        return "\n".join(lines) + "\n"


_FIXED_WIRE = {"double": (1, "<f8"), "float": (5, "<f4")}  # wire type, little-endian dtype
_VARINT_KINDS = ("int64", "int32", "uint32", "uint64", "bool")


def _varint(value: int) -> bytes:
    value &= (1 << 64) - 1  # negative ints: 64-bit two's complement, as protobuf does
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _varint_columns(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Varint bytes of ``(T,)`` integers as ``(T, w)`` uint8 cells and the ``(T, w)`` bytes a
    proto3 field holds (none for a zero: proto3 leaves it out); ``w`` is the length of the longest
    (at most 10: a 64-bit value in 7-bit groups). Built a byte column at a time: numpy's
    ``(T, 1)``-by-``(w,)`` broadcasts take a slow path, ~20x these 1-D passes."""
    raw = values.astype(np.int64).view(np.uint64)  # negative: 64-bit two's complement
    width = max(1, -(-int(raw.max(initial=0)).bit_length() // 7))
    cells = np.empty((len(raw), width), np.uint8)
    kept = np.empty((len(raw), width), bool)
    for k in range(width):
        group = raw >> np.uint64(7 * k)  # this byte's 7 bits and every higher one
        cells[:, k] = (group & np.uint64(0x7F)) | (group > np.uint64(0x7F)) * np.uint64(0x80)  # 0x80: more follow
        kept[:, k] = group != 0
    return cells, kept


def _constant_rows(data: bytes, count: int) -> np.ndarray:
    """``(count, len(data))`` read-only ``uint8`` rows that all are ``data`` (one copy in memory)."""
    return np.ndarray((count, len(data)), np.uint8, data, strides=(0, 1))


Block = tuple[np.ndarray, np.ndarray]
"""``(cells, keep)``: ``(T, w)`` uint8 bytes of one field part and which of them a message holds
(``keep`` broadcasts to ``cells``: ``(1, 1)`` always, ``(T, 1)`` per message, ``(T, w)`` per byte)."""


def table_rows(values: np.ndarray, count: int) -> np.ndarray:
    """``values`` as ``(count, values per row)``; a table of no rows keeps its row width (numpy
    cannot infer a ``-1`` dimension of an empty array)."""
    return values.reshape(count, -1) if count else values.reshape(0, math.prod(values.shape[1:]))


def encode_table(message_type: MessageType, count: int, arrays: Mapping[str, np.ndarray]) -> list[Block] | None:
    """Protobuf wire bytes of ``count`` messages built from column arrays, or ``None`` when unsupported.

    Returns blocks (:data:`Block`) in field order: message ``i`` is the concatenation over blocks
    of ``cells[i][keep[i]]``. Supports scalar numeric fields and repeated ``double``/``float``
    (packed) -- the per-frame records of this project. Each message equals
    ``SerializeToString(deterministic=True)``: fields in number order, proto3 defaults (zero
    scalars, empty arrays) left out.
    """
    fields = {f.name: (number, f) for number, f in enumerate(message_type.fields, start=1)}
    unknown = set(arrays) - set(fields)
    if unknown:
        raise ValueError(f"{message_type.full_name} has no fields {sorted(unknown)}; fields: {list(fields)}")
    always = np.ones((1, 1), bool)
    blocks: list[Block] = []
    for name, (number, f) in sorted(((n, fields[n]) for n in arrays), key=lambda item: item[1][0]):
        if f.kind in _FIXED_WIRE:
            wire, dtype = _FIXED_WIRE[f.kind]
            values = table_rows(np.asarray(arrays[name], dtype=dtype), count)
            if values.shape[1] > 1 and values.strides[1] != values.itemsize:  # rows may be apart, not their values
                values = np.ascontiguousarray(values)
            width = values.shape[1] * values.itemsize
            row_bytes = values.view(np.uint8)  # (count, width), sharing the values' memory
            if f.repeated:
                if width:
                    header = _varint(number << 3 | 2) + _varint(width)
                    blocks += [(_constant_rows(header, count), always), (row_bytes, always)]
            elif values.shape[1] != 1:
                raise ValueError(f"{message_type.full_name}.{name} is scalar but got {values.shape[1]} values per row")
            else:
                present = values.view(f"<u{values.itemsize}") != 0  # any bit set: -0.0 is written, as protobuf does
                blocks += [(_constant_rows(_varint(number << 3 | wire), count), present), (row_bytes, present)]
        elif f.kind in _VARINT_KINDS and not f.repeated:
            values = np.asarray(arrays[name]).reshape(count)
            varint, kept = _varint_columns(values)
            blocks += [(_constant_rows(_varint(number << 3), count), kept[:, :1]), (varint, kept)]
        else:
            return None
    return blocks
