"""The toolkit's one MCAP layer: self-describing protobuf channels, deterministic bytes, indexed reads.

Every stage writes its artifacts through this module (human motion, retargeted qpos, canonical
features, latents), so all of them open in any MCAP tool (Foxglove, ``mcap cat``) and decode
without our code.

Why protobuf: MCAP's best-supported self-describing encoding. Each channel's schema record holds
the serialized ``FileDescriptorSet`` of its message type (schema encoding ``protobuf``), which is
exactly what ``mcap-protobuf-support``'s decoder (and Foxglove, and the C++/Go/Rust readers) need to
decode. ``protoc`` is not needed: message types are declared as :class:`MessageType` (a few
:class:`Field` lines; :mod:`crossbfm.datasets.mcap_schema`, re-exported here), their descriptors
are built with ``google.protobuf.descriptor_pb2``, and :meth:`MessageType.proto_text` renders the
equivalent ``.proto`` source for humans (``human_motion.proto`` next to this module is that
rendering, kept in sync by a test).

Adding a per-frame record type is one declaration::

    LATENT_FRAME = MessageType("crossbfm.LatentFrame", (
        Field("frame", "int64"), Field("z", "float", repeated=True, doc="(256,) latent"),
    ))
    with McapWriter(path) as out:
        out.add_channel("/latent", LATENT_FRAME)
        out.write_frames("/latent", log_time_ns, frame=frames, z=z)  # z: (T, 256)
    with McapReader(path) as mcap_in:
        arrays = mcap_in.read_arrays("/latent", start_ns=..., end_ns=...)  # {"z": (N, 256), ...}

Speed: :meth:`McapWriter.write_frames` encodes numeric per-frame records straight from numpy
columns (:func:`encode_table`) and frames, chunks and indexes them as whole arrays
(:mod:`crossbfm.datasets.mcap_file`), so writing costs about what compression does; still one
message per frame.

Determinism: the same calls give byte-identical files. Nothing reads the clock (log/publish
times come from the data; attachment times default to 0), the header's library string is fixed,
messages are serialized with ``deterministic=True``, and chunking (``chunk_size`` bytes) and
compression (lz4, :mod:`crossbfm.datasets.mcap_file` says why) are fixed. Files are written to a
temporary name and renamed on close.

Integrity: every chunk carries the CRC-32 of its uncompressed records and the reader checks it
for each chunk it reads (lz4, unlike zstd, decodes most damaged input without an error).

Time ranges are half-open ``[start_ns, end_ns)`` in log time; the reader seeks through the
MCAP chunk index, so a short range of a long file reads only the chunks it needs.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from crossbfm.datasets.mcap_file import ChunkedMcapFile, MessageRecords
from crossbfm.datasets.mcap_schema import SCALAR_KINDS, Block, Field, MessageType, encode_table, table_rows
from crossbfm.errors import InputError

__all__ = ["SCALAR_KINDS", "Field", "McapReader", "McapWriter", "MessageType", "encode_table"]

LIBRARY = "crossbfm"
PROFILE = "crossbfm"
DEFAULT_CHUNK_SIZE = 1 << 20


class McapWriter:
    """Deterministic MCAP writer; use as a context manager. Publishes ``path`` atomically on close."""

    def __init__(self, path: str | Path, *, chunk_size: int = DEFAULT_CHUNK_SIZE) -> None:
        self.path = Path(path)
        self._tmp_path = self.path.with_name(f".{self.path.name}.tmp")
        self._file = open(self._tmp_path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = ChunkedMcapFile(self._file, chunk_size=chunk_size, profile=PROFILE, library=LIBRARY)
        self._channels: dict[str, tuple[int, MessageType]] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[str, int] = {}

    def add_channel(self, topic: str, message_type: MessageType, metadata: Mapping[str, str] | None = None) -> None:
        if topic in self._channels:
            raise ValueError(f"{self.path}: channel {topic!r} already added")
        if message_type.full_name not in self._schemas:
            self._schemas[message_type.full_name] = self._writer.add_schema(
                name=message_type.full_name, encoding="protobuf", data=message_type.schema_bytes
            )
        channel_id = self._writer.add_channel(
            topic=topic,
            message_encoding="protobuf",
            schema_id=self._schemas[message_type.full_name],
            metadata=dict(sorted((metadata or {}).items())),
        )
        self._channels[topic] = (channel_id, message_type)
        self._sequence[topic] = 0

    def write(self, topic: str, log_time_ns: int, message: Any) -> None:
        """Write one message (a protobuf instance or a mapping of field values) at ``log_time_ns``."""
        _, message_type = self._channel(topic)
        if isinstance(message, Mapping):
            message = message_type.make(**message)
        payload = np.frombuffer(message.SerializeToString(deterministic=True), np.uint8)[None, :]
        self._add(topic, np.array([log_time_ns], np.int64), [(payload, np.ones((1, 1), bool))])

    def _add(self, topic: str, log_time_ns: np.ndarray, blocks: list[Block]) -> None:
        channel_id, _ = self._channels[topic]
        first = self._sequence[topic]
        sequence = np.arange(first, first + len(log_time_ns), dtype=np.uint32)
        self._writer.add_messages(MessageRecords(channel_id, sequence, log_time_ns, blocks))
        self._sequence[topic] = first + len(log_time_ns)

    def write_frames(self, topic: str, log_time_ns: np.ndarray, **arrays: np.ndarray) -> None:
        """One message per row: ``arrays[name][i]`` fills field ``name`` of message ``i``.

        Repeated fields take ``(T, ...)`` arrays (flattened per row), scalar fields ``(T,)``.
        Numeric messages are encoded straight from the arrays (:func:`encode_table`, the same bytes
        protobuf's deterministic serializer writes); others go through the protobuf classes.
        """
        _, message_type = self._channel(topic)
        count = len(log_time_ns)
        for name, values in arrays.items():
            if len(values) != count:
                raise ValueError(f"{self.path}:{topic}: field {name!r} has {len(values)} rows, expected {count}")
        times = np.asarray(log_time_ns, dtype=np.int64)
        encoded = encode_table(message_type, count, arrays)
        if encoded is not None:
            self._add(topic, times, encoded)
            return
        repeated = {f.name for f in message_type.fields if f.repeated}
        columns = {
            name: (table_rows(np.asarray(v), count).tolist() if name in repeated else np.asarray(v).tolist())
            for name, v in arrays.items()
        }
        for i, t in enumerate(times.tolist()):
            message = message_type.message_class()
            for name, column in columns.items():
                if name in repeated:
                    getattr(message, name).extend(column[i])
                else:
                    setattr(message, name, column[i])
            self.write(topic, t, message)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in sorted(data.items())})

    def add_attachment(self, name: str, data: bytes, media_type: str, log_time_ns: int = 0) -> None:
        self._writer.add_attachment(name, data, media_type, int(log_time_ns), int(log_time_ns))

    def _channel(self, topic: str) -> tuple[int, MessageType]:
        try:
            return self._channels[topic]
        except KeyError:
            raise ValueError(f"{self.path}: no channel {topic!r}; added: {sorted(self._channels)}") from None

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()
        os.replace(self._tmp_path, self.path)

    def abort(self) -> None:
        """Drop the partial file (called when the ``with`` block raises)."""
        self._file.close()
        self._tmp_path.unlink(missing_ok=True)

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class McapReader:
    """Indexed reader; decodes with the schemas stored in the file (no :class:`MessageType` needed)."""

    def __init__(self, path: str | Path) -> None:
        import struct

        import zstandard
        from google.protobuf.message import DecodeError
        from mcap.exceptions import McapError
        from mcap.reader import make_reader
        from mcap_protobuf.decoder import DecoderFactory

        self.path = Path(path)
        try:
            self._file = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise InputError(f"{self.path}: cannot open MCAP file: {exc.strerror}") from None
        self._errors: tuple[type[BaseException], ...] = (
            McapError,
            DecodeError,
            zstandard.ZstdError,  # files written before the toolkit's chunks were lz4
            RuntimeError,  # lz4.frame: a frame it cannot decode
            struct.error,
            ValueError,
            EOFError,
            KeyError,
        )
        try:
            self._reader = make_reader(self._file, validate_crcs=True, decoder_factories=[DecoderFactory()])
            self._summary = self._reader.get_summary()
        except self._errors as exc:
            self._file.close()
            raise InputError(f"{self.path}: not a readable MCAP file: {exc}") from None
        if self._summary is None:
            self._file.close()
            raise InputError(f"{self.path}: MCAP file has no summary section (truncated?)")

    @property
    def topics(self) -> dict[str, str]:
        """``{topic: schema name}``."""
        schemas = self._summary.schemas
        return {c.topic: schemas[c.schema_id].name for c in self._summary.channels.values()}

    def channel_metadata(self, topic: str) -> dict[str, str]:
        return dict(self._channel(topic).metadata)

    def message_count(self, topic: str) -> int:
        counts = self._summary.statistics.channel_message_counts
        return counts.get(self._channel(topic).id, 0)

    def iter_messages(
        self, topic: str, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[tuple[int, Any]]:
        """``(log_time_ns, decoded message)`` in ``[start_ns, end_ns)``, in log-time order."""
        self._channel(topic)
        try:
            for _, _, message, decoded in self._reader.iter_decoded_messages(
                topics=[topic], starting_at=start_ns, ending_before=end_ns
            ):
                yield message.log_time, decoded
        except self._errors as exc:
            raise InputError(f"{self.path}: corrupt MCAP data in channel {topic!r}: {exc}") from None

    def read_arrays(
        self, topic: str, start_ns: int | None = None, end_ns: int | None = None, fields: Sequence[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Stack messages into arrays: repeated fields ``(N, n)``, scalars ``(N,)``, plus ``log_time_ns``.

        ``fields`` limits the decoded fields (``()``: log times only, without decoding messages).
        """
        if fields is not None and len(fields) == 0:
            return {"log_time_ns": np.array(self._log_times(topic, start_ns, end_ns), dtype=np.int64)}
        times: list[int] = []
        columns: dict[str, list] = {name: [] for name in fields or ()}
        for log_time, message in self.iter_messages(topic, start_ns, end_ns):
            if not times and fields is not None:
                missing = set(fields) - {d.name for d in message.DESCRIPTOR.fields}
                if missing:
                    known = [d.name for d in message.DESCRIPTOR.fields]
                    raise InputError(f"{self.path}:{topic}: no fields {sorted(missing)}; fields: {known}")
            times.append(log_time)
            for descriptor in message.DESCRIPTOR.fields:
                if fields is None or descriptor.name in columns:
                    columns.setdefault(descriptor.name, []).append(getattr(message, descriptor.name))
        arrays = {"log_time_ns": np.array(times, dtype=np.int64)}
        for name, column in columns.items():
            try:
                arrays[name] = np.array([v if isinstance(v, (int, float, str, bytes)) else list(v) for v in column])
            except ValueError:
                raise InputError(f"{self.path}:{topic}: field {name!r} has rows of different lengths") from None
        return arrays

    def _log_times(self, topic: str, start_ns: int | None, end_ns: int | None) -> list[int]:
        channel_id = self._channel(topic).id
        try:
            return [
                message.log_time
                for _, channel, message in self._reader.iter_messages(
                    topics=[topic], starting_at=start_ns, ending_before=end_ns
                )
                if channel.id == channel_id
            ]
        except self._errors as exc:
            raise InputError(f"{self.path}: corrupt MCAP data in channel {topic!r}: {exc}") from None

    def metadata(self, name: str) -> dict[str, str]:
        for record in self._reader.iter_metadata():
            if record.name == name:
                return dict(record.metadata)
        raise InputError(f"{self.path}: no metadata record {name!r}")

    def attachment(self, name: str) -> bytes:
        for record in self._reader.iter_attachments():
            if record.name == name:
                return bytes(record.data)
        raise InputError(f"{self.path}: no attachment {name!r}")

    def _channel(self, topic: str) -> Any:
        for channel in self._summary.channels.values():
            if channel.topic == topic:
                return channel
        raise InputError(f"{self.path}: no channel {topic!r}; channels: {sorted(self.topics)}")

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> McapReader:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
