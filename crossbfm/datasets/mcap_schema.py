"""Protobuf message types declared in Python, and a fast encoder for per-frame numeric records.

:class:`MessageType` builds its ``FileDescriptorProto`` with ``google.protobuf.descriptor_pb2``
(no ``protoc``), gives the serialized ``FileDescriptorSet`` that :mod:`crossbfm.datasets.mcap_io`
stores in each channel's schema record, a message class, and the equivalent ``.proto`` text.
:func:`encode_rows` writes the wire bytes of many numeric messages straight from numpy columns
(byte-identical to protobuf's deterministic serializer, several times faster for arrays).
"""

from __future__ import annotations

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


def encode_rows(message_type: MessageType, count: int, arrays: Mapping[str, np.ndarray]) -> list[bytes] | None:
    """Protobuf wire bytes of ``count`` messages built from column arrays, or ``None`` when unsupported.

    Supports scalar numeric fields and repeated ``double``/``float`` (packed) -- the per-frame
    records of this project. Output equals ``SerializeToString(deterministic=True)``: fields in
    number order, proto3 defaults (zero scalars, empty arrays) left out.
    """
    fields = {f.name: (number, f) for number, f in enumerate(message_type.fields, start=1)}
    unknown = set(arrays) - set(fields)
    if unknown:
        raise ValueError(f"{message_type.full_name} has no fields {sorted(unknown)}; fields: {list(fields)}")
    columns: list[list[bytes]] = []
    for name, (number, f) in sorted(((n, fields[n]) for n in arrays), key=lambda item: item[1][0]):
        if f.kind in _FIXED_WIRE:
            wire, dtype = _FIXED_WIRE[f.kind]
            values = np.ascontiguousarray(np.asarray(arrays[name], dtype=np.float64).reshape(count, -1), dtype=dtype)
            width = values.shape[1] * values.itemsize
            blob = values.tobytes()
            rows = [blob[i * width : (i + 1) * width] for i in range(count)]
            if f.repeated:
                header = _varint(number << 3 | 2) + _varint(width) if width else b""
                columns.append([header + row for row in rows])
            elif values.shape[1] != 1:
                raise ValueError(f"{message_type.full_name}.{name} is scalar but got {values.shape[1]} values per row")
            else:
                tag = _varint(number << 3 | wire)
                columns.append([tag + row if any(row) else b"" for row in rows])
        elif f.kind in _VARINT_KINDS and not f.repeated:
            tag = _varint(number << 3)
            columns.append(
                [tag + _varint(int(v)) if v else b"" for v in np.asarray(arrays[name]).reshape(count).tolist()]
            )
        else:
            return None
    return [b"".join(parts) for parts in zip(*columns, strict=True)] if columns else [b""] * count
