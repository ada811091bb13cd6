"""Chunked, indexed MCAP file writing with whole columns of messages at once.

The ``mcap`` package's :class:`mcap.writer.Writer` takes one message per call and spends about ten
Python calls on each (record framing, index entry, statistics); for per-frame records that is most
of a stage's write time. :class:`ChunkedMcapFile` writes the same file layout (header, lz4 chunks,
a message index per channel after each chunk, schemas, channels, statistics, chunk / metadata /
attachment indexes and summary offsets in the summary, CRCs) but takes a block of message records
built with numpy (:func:`message_records`) and cuts it into chunks with array arithmetic. Every
record other than messages, message indexes and chunks (framed here field for field as
``mcap.records.Chunk`` frames them, so the compressed bytes go to the stream without being copied
through a record builder) is serialized by ``mcap.records``, so the file is read by ``mcap``'s own
reader (and Foxglove, ``mcap cat``) like one written by ``mcap.writer``.

Deterministic: bytes depend only on the calls (no clock; fixed compression and chunk size).

Compression: lz4 frames, as ``mcap.writer`` writes them for ``CompressionType.LZ4``
(``lz4.frame.compress`` with its defaults), in 1 MiB chunks (``mcap_io``'s default). The per-frame records are float64
columns, which no fast codec shrinks much. ``benchmarks/mcap_compression.py`` on the 16 real
LAFAN1 clips' chunks (load 7 on 2 cores, frames per CPU s): zstd level 3 (this module's codec
before) keeps 90.8 % of the bytes and compresses 30k frames/s, zstd level 1 91.1 % at 92k, zstd
level -1 94.8 % at 161k, lz4 95.6 % at 393k, and lz4 decompresses 2.1M against zstd's 0.2-0.3M.
zstd level 1 would still cost half the CPU of parse and FK together (48k frames/s there), lz4 an
eighth, for 5 % more disk. 256 KiB or 4 MiB chunks are no faster. Readers need the ``lz4`` package
(``mcap``'s reader, Foxglove and ``mcap cat`` decode lz4 chunks); files written with zstd chunks
before still read.
"""

from __future__ import annotations

import itertools
import struct
import zlib
from collections import defaultdict
from collections.abc import Sequence
from typing import BinaryIO

import lz4.frame
import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from crossbfm.datasets.mcap_schema import Block

MAGIC = b"\x89MCAP0\r\n"
COMPRESSION = "lz4"
"""Compression of every chunk (the module docstring says why)."""
MESSAGE_HEADER = np.dtype(
    [("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"), ("log", "<u8"), ("publish", "<u8")]
)
"""A message record's framing: opcode, record length, then the message's fixed fields (31 bytes)."""


def message_records(
    channel_id: int, sequence: np.ndarray, log_time_ns: np.ndarray, blocks: Sequence[Block]
) -> tuple[np.ndarray, np.ndarray]:
    """MCAP message records of ``T`` messages, concatenated as ``uint8``, and each record's length ``(T,)``.

    Message ``i``'s payload is the concatenation over ``blocks`` of ``cells[i][keep[i]]``
    (:func:`crossbfm.datasets.mcap_schema.encode_table`). Publish time = log time. The records
    are written once, into one buffer, a run of messages at a time: consecutive messages that keep
    the same bytes of every block (proto3 leaves out zero scalars, a varint's length changes at
    powers of 128: a handful of runs per clip) have records of one length, so the run is a
    rectangle of the buffer, filled block by block with the columns its messages keep.
    """
    count = len(log_time_ns)
    changed = np.zeros(max(count - 1, 0), bool)  # message i + 1 keeps other bytes than message i
    for _, keep in blocks:
        if len(keep) == count and count > 1:  # kept bytes per message: a 1-D pass per byte column
            for column in keep.T:
                changed |= column[1:] != column[:-1]
    edges = np.flatnonzero(changed) + 1
    bounds = [0, *edges.tolist(), count] if count else [0]
    runs = []  # (first, stop, [(cells, kept columns: a slice, or a (w,) bool row, kept width)])
    for first, stop in itertools.pairwise(bounds):
        kept = []
        for cells, keep in blocks:
            row = keep[first if len(keep) == count else 0]
            width = int(np.count_nonzero(row)) if len(row) > 1 else cells.shape[1] * bool(row[0])
            if width:  # a varint keeps a prefix of its cells: a slice, no copy
                kept.append((cells, slice(0, width) if row[:width].all() else row, width))
        runs.append((first, stop, kept))
    run_lengths = [MESSAGE_HEADER.itemsize + sum(width for _, _, width in kept) for _, _, kept in runs]
    lengths = np.repeat(np.array(run_lengths, np.int64), [stop - first for first, stop, _ in runs])
    records = np.empty(int(lengths.sum()), np.uint8)
    begin = 0
    for (first, stop, kept), length in zip(runs, run_lengths, strict=True):
        rows = records[begin : begin + (stop - first) * length].reshape(stop - first, length)
        header = rows[:, : MESSAGE_HEADER.itemsize].view(MESSAGE_HEADER)[:, 0]  # the framing, in place
        header["opcode"] = Opcode.MESSAGE
        header["length"] = length - 9  # the record's body: after opcode and length
        header["channel"] = channel_id
        header["sequence"] = sequence[first:stop]
        header["log"] = log_time_ns[first:stop]
        header["publish"] = log_time_ns[first:stop]
        column = MESSAGE_HEADER.itemsize
        for cells, columns, width in kept:
            rows[:, column : column + width] = cells[first:stop, columns]
            column += width
        begin += (stop - first) * length
    return records, lengths


class ChunkedMcapFile:
    """An MCAP file being written to ``stream``; call :meth:`finish` once, then close the stream."""

    def __init__(self, stream: BinaryIO, *, chunk_size: int, profile: str, library: str) -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._message_counts: dict[int, int] = defaultdict(int)
        self._times: list[tuple[int, int]] = []  # (min, max) log time of each chunk
        self._pending: list[tuple[int, memoryview, np.ndarray, np.ndarray]] = []  # (channel, records, lengths, times)
        self._pending_size = 0
        self._metadata_count = self._attachment_count = 0
        stream.write(MAGIC)
        self._write_record(Header(profile, library))

    def _write_record(self, record: object) -> tuple[int, int]:
        """Serialize one ``mcap.records`` record to the stream; returns its offset and length."""
        builder = RecordBuilder()
        record.write(builder)  # type: ignore[attr-defined]
        data = builder.end()
        offset = self._stream.tell()
        self._stream.write(data)
        return offset, len(data)

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._write_record(schema)
        return schema.id

    def add_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=metadata,
        )
        self._channels.append(channel)
        self._write_record(channel)
        return channel.id

    def add_messages(self, channel_id: int, records: np.ndarray, lengths: np.ndarray, log_time_ns: np.ndarray) -> None:
        """Append message records (:func:`message_records`), starting a new chunk past ``chunk_size`` bytes."""
        self._message_counts[channel_id] += len(lengths)
        ends = np.cumsum(lengths)
        view = memoryview(records)  # chunks take slices of it without copying
        first = 0
        while first < len(lengths):
            # a chunk is closed by the record that takes it past chunk_size (as mcap.writer does)
            base = int(ends[first - 1]) if first else 0
            room = self._chunk_size - self._pending_size
            stop = min(len(lengths), int(np.searchsorted(ends, base + room, side="right")) + 1)
            self._pending.append(
                (channel_id, view[base : int(ends[stop - 1])], lengths[first:stop], log_time_ns[first:stop])
            )
            self._pending_size += int(ends[stop - 1]) - base
            first = stop
            if self._pending_size > self._chunk_size:
                self._finish_chunk()

    def _finish_chunk(self) -> None:
        if not self._pending:
            return
        channel_ids = [channel_id for channel_id, _, _, _ in self._pending]
        if len(self._pending) == 1:  # the usual chunk: one piece of one add_messages call
            _, data, lengths, times = self._pending[0]
        else:
            data = b"".join(records for _, records, _, _ in self._pending)
            lengths = np.concatenate([n for _, _, n, _ in self._pending])
            times = np.concatenate([t for _, _, _, t in self._pending])
        offsets = np.cumsum(lengths) - lengths
        compressed = lz4.frame.compress(data)
        start_time, end_time = int(times.min()), int(times.max())
        # the Chunk record as mcap.records.Chunk.write frames it, with its compressed bytes written
        # straight to the stream rather than copied through a RecordBuilder
        compression = COMPRESSION.encode()
        fields = struct.pack("<QQQII", start_time, end_time, len(data), zlib.crc32(data), len(compression))
        fields += compression + struct.pack("<Q", len(compressed))
        chunk_offset = self._stream.tell()
        self._stream.write(struct.pack("<BQ", Opcode.CHUNK, len(fields) + len(compressed)) + fields)
        self._stream.write(compressed)
        index_start = self._stream.tell()
        if len(set(channel_ids)) == 1:
            messages_of = {channel_ids[0]: slice(None)}
        else:
            channels = np.repeat(channel_ids, [len(n) for _, _, n, _ in self._pending])
            messages_of = {c: channels == c for c in dict.fromkeys(channel_ids)}  # first-seen order
        index_offsets = {}
        for channel_id, chosen in messages_of.items():
            entries = np.empty((len(offsets[chosen]), 2), "<u8")  # (log time, offset in the chunk) per message
            entries[:, 0], entries[:, 1] = times[chosen], offsets[chosen]
            index_offsets[channel_id] = self._stream.tell()
            self._stream.write(
                struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + entries.nbytes, channel_id, entries.nbytes)
            )
            self._stream.write(entries)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start_time,
                message_end_time=end_time,
                chunk_start_offset=chunk_offset,
                chunk_length=index_start - chunk_offset,
                message_index_offsets=index_offsets,
                message_index_length=self._stream.tell() - index_start,
                compression=COMPRESSION,
                compressed_size=len(compressed),
                uncompressed_size=len(data),
            )
        )
        self._times.append((start_time, end_time))
        self._pending, self._pending_size = [], 0

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset, length = self._write_record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self._metadata_count += 1

    def add_attachment(self, name: str, data: bytes, media_type: str, log_time_ns: int, create_time_ns: int) -> None:
        attachment = Attachment(
            create_time=create_time_ns, log_time=log_time_ns, name=name, media_type=media_type, data=data
        )
        offset, length = self._write_record(attachment)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                create_time=create_time_ns,
                log_time=log_time_ns,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )
        self._attachment_count += 1

    def finish(self) -> None:
        """Close the last chunk, write the summary section, footer and closing magic."""
        self._finish_chunk()
        self._write_record(DataEnd(0))
        summary_start = self._stream.tell()
        builder = RecordBuilder()
        offsets = []
        statistics = Statistics(
            attachment_count=self._attachment_count,
            channel_count=len(self._channels),
            channel_message_counts=dict(self._message_counts),
            chunk_count=len(self._chunk_indexes),
            message_count=sum(self._message_counts.values()),
            metadata_count=self._metadata_count,
            message_start_time=min((t for t, _ in self._times), default=0),
            message_end_time=max((t for _, t in self._times), default=0),
            schema_count=len(self._schemas),
        )
        groups = (
            (Opcode.SCHEMA, self._schemas),
            (Opcode.CHANNEL, self._channels),
            (Opcode.STATISTICS, [statistics]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        )
        for opcode, records in groups:
            group_start = builder.count
            for record in records:
                record.write(builder)
            offsets.append(SummaryOffset(opcode, summary_start + group_start, builder.count - group_start))
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        footer_prefix = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_prefix, zlib.crc32(summary))
        self._stream.write(summary)
        self._write_record(
            Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc)
        )
        self._stream.write(MAGIC)
