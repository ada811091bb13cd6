"""Chunked, indexed MCAP file writing with whole columns of messages at once.

The ``mcap`` package's :class:`mcap.writer.Writer` takes one message per call and spends about ten
Python calls on each (record framing, index entry, statistics); for per-frame records that is most
of a stage's write time. :class:`ChunkedMcapFile` writes the same file layout (header, lz4 chunks,
a message index per channel after each chunk, schemas, channels, statistics, chunk / metadata /
attachment indexes and summary offsets in the summary, CRCs) but takes a block of messages laid
out with numpy (:class:`MessageRecords`), cuts it into chunks with array arithmetic and writes
each chunk's records straight into one reused chunk buffer (so they are still in cache when lz4
and the CRC read them). Every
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


class MessageRecords:
    """MCAP message records of ``T`` messages of one channel, laid out but not yet written:
    :meth:`write_into` writes those of any range of messages into a caller's buffer (a chunk's).

    Message ``i``'s payload is the concatenation over ``blocks`` of ``cells[i][keep[i]]``
    (:func:`crossbfm.datasets.mcap_schema.encode_table`). Publish time = log time. Consecutive
    messages that keep the same bytes of every block (proto3 leaves out zero scalars, a varint's
    length changes at powers of 128: a handful of runs per clip) have records of one length, so a
    run's records are a rectangle of the buffer, filled block by block with the columns its
    messages keep.
    """

    def __init__(self, channel_id: int, sequence: np.ndarray, log_time_ns: np.ndarray, blocks: Sequence[Block]) -> None:
        count = len(log_time_ns)
        self.channel_id = channel_id
        self.sequence = sequence
        self.log_time_ns = log_time_ns
        per_message = [len(keep) == count and count > 1 for _, keep in blocks]  # keep varies by message
        changed = np.zeros(max(count - 1, 0), bool)  # message i + 1 keeps other bytes than message i
        for (_, keep), varies in zip(blocks, per_message, strict=True):
            for column in keep.T if varies else ():  # kept bytes per message: a 1-D pass per byte column
                changed |= column[1:] != column[:-1]
        edges = np.flatnonzero(changed) + 1
        self._starts = np.array([0, *edges.tolist()] if count else [0], np.int64)
        bounds = [*self._starts.tolist(), count] if count else [0]
        self._runs = []  # (first, stop, record length, [(the run's kept bytes: a "V<width>" column, width)])
        for first, stop in itertools.pairwise(bounds):
            kept = []
            for (cells, keep), varies in zip(blocks, per_message, strict=True):
                row = keep[first if varies else 0]
                if len(row) == 1:  # the whole block or none of it
                    width = cells.shape[1] if row[0] else 0
                    columns = slice(0, width)
                else:  # a varint keeps a prefix of its cells: a slice, no copy
                    width = int(np.count_nonzero(row))
                    columns = slice(0, width) if row[:width].all() else row
                if width:  # a message's kept bytes as one element: a copy is one 1-D pass, not a loop per row
                    kept.append((cells[first:stop, columns].view(f"V{width}")[:, 0], width))
            self._runs.append((first, stop, MESSAGE_HEADER.itemsize + sum(width for _, width in kept), kept))
        self.lengths = np.repeat(
            np.array([length for _, _, length, _ in self._runs], np.int64),
            [stop - first for first, stop, _, _ in self._runs],
        )
        """``(T,)`` each record's length [bytes]."""

    def write_into(self, first: int, stop: int, out: np.ndarray) -> None:
        """Write the records of messages ``first`` to ``stop - 1`` into ``out`` (``uint8``, exactly
        their total length), each byte once."""
        begin = 0
        run = int(np.searchsorted(self._starts, first, side="right")) - 1
        while first < stop:
            run_first, run_stop, length, kept = self._runs[run]
            a, b = first, min(stop, run_stop)  # messages a to b - 1: the run's a - run_first to b - run_first - 1
            rows = out[begin : begin + (b - a) * length].reshape(b - a, length)
            # the framing, in place: opcode, the record's body length (after opcode and length) and
            # channel, one 11-byte constant, then sequence and times
            prefix = struct.pack("<BQH", Opcode.MESSAGE, length - 9, self.channel_id)
            rows[:, : len(prefix)].view(f"V{len(prefix)}")[:, 0] = np.void(prefix)
            header = rows[:, : MESSAGE_HEADER.itemsize].view(MESSAGE_HEADER)[:, 0]
            header["sequence"] = self.sequence[a:b]
            header["log"] = self.log_time_ns[a:b]
            header["publish"] = self.log_time_ns[a:b]
            column = MESSAGE_HEADER.itemsize
            for message_bytes, width in kept:
                rows[:, column : column + width].view(f"V{width}")[:, 0] = message_bytes[a - run_first : b - run_first]
                column += width
            begin += (b - a) * length
            first, run = b, run + 1


class ChunkedMcapFile:
    """An MCAP file being written to ``stream``; call :meth:`finish` once, then close the stream."""

    def __init__(self, stream: BinaryIO, *, chunk_size: int, profile: str, library: str) -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._schemas: list[bytes] = []  # serialized records, written again in the summary
        self._channels: list[bytes] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._message_counts: dict[int, int] = defaultdict(int)
        self._times: list[tuple[int, int]] = []  # (min, max) log time of each chunk
        self._chunk = np.empty(0, np.uint8)  # the records of the chunk being filled: its first _pending_size bytes
        self._pending: list[tuple[int, np.ndarray, int, int]] = []  # (channel, index entries, log time range) per piece
        self._pending_size = 0
        self._metadata_count = self._attachment_count = 0
        stream.write(MAGIC)
        self._write_record(Header(profile, library))

    def _write_record(self, record: object) -> tuple[int, bytes]:
        """Serialize one ``mcap.records`` record to the stream; returns its offset and bytes."""
        builder = RecordBuilder()
        record.write(builder)  # type: ignore[attr-defined]
        data = builder.end()
        offset = self._stream.tell()
        self._stream.write(data)
        return offset, data

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = len(self._schemas) + 1
        self._schemas.append(self._write_record(Schema(id=schema_id, name=name, encoding=encoding, data=data))[1])
        return schema_id

    def add_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        channel_id = len(self._channels) + 1
        channel = Channel(
            id=channel_id, topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata=metadata
        )
        self._channels.append(self._write_record(channel)[1])
        return channel_id

    def add_messages(self, records: MessageRecords) -> None:
        """Append message records, starting a new chunk past ``chunk_size`` bytes.

        Each record is written straight into the chunk being filled: one buffer of about
        ``chunk_size`` bytes reused for every chunk, so a chunk's records are still in cache when
        they are compressed and checksummed, and no record is written anywhere else.

        Every array pass of the call (where the chunks are cut, each record's message index entry,
        each piece's log time range) is made before the first record is written, so the loop over
        chunks only copies, compresses, checksums and writes. numpy's arithmetic, comparison and
        reduction loops use AVX-512 where the CPU has it, and some CPUs (Skylake-SP Xeons, as on
        this project's machine) then run the core at a lower clock for a while: with such passes
        between chunks (each chunk's offsets, time range), lz4 took 1.09-1.26x and the CRC
        1.20-1.36x the time the ``mcap`` package takes on the same bytes in the same process, and
        1.01-1.09x / 0.99-1.03x without (a 3,945-frame clip, 3 runs each, load 0.5-0.8)."""
        lengths = records.lengths
        count = len(lengths)
        self._message_counts[records.channel_id] += count
        if not count:
            return
        ends = np.cumsum(lengths)
        # the pieces of the chunks this call fills: (first, stop, where the piece begins and ends in
        # its chunk); a chunk is closed by the record that takes it past chunk_size (as mcap.writer does)
        pieces = []
        first, begin = 0, self._pending_size
        while first < count:
            base = int(ends[first - 1]) if first else 0
            stop = min(count, int(np.searchsorted(ends, base + self._chunk_size - begin, side="right")) + 1)
            end = begin + int(ends[stop - 1]) - base
            pieces.append((first, stop, begin, end))
            first, begin = stop, 0 if end > self._chunk_size else end
        firsts = np.array([first for first, _, _, _ in pieces])
        starts = ends - lengths  # each record's offset from the call's first record
        shifts = np.array([begin for _, _, begin, _ in pieces]) - starts[firsts]
        entries = np.empty((count, 2), "<u8")  # the message index entries: (log time, offset in the chunk)
        entries[:, 0] = records.log_time_ns
        entries[:, 1] = starts + np.repeat(shifts, np.diff(np.append(firsts, count)))
        time_ranges = zip(
            np.minimum.reduceat(records.log_time_ns, firsts).tolist(),
            np.maximum.reduceat(records.log_time_ns, firsts).tolist(),
            strict=True,
        )
        capacity = self._chunk_size + int(lengths.max())  # room for the record that crosses chunk_size
        for (first, stop, begin, end), (start_time, end_time) in zip(pieces, time_ranges, strict=True):
            if end > len(self._chunk):  # the first chunk, or a record past chunk_size
                grown = np.empty(max(end, capacity), np.uint8)
                grown[:begin] = self._chunk[:begin]
                self._chunk = grown
            records.write_into(first, stop, self._chunk[begin:end])
            self._pending.append((records.channel_id, entries[first:stop], start_time, end_time))
            self._pending_size = end
            if end > self._chunk_size:
                self._finish_chunk()

    def _finish_chunk(self) -> None:
        if not self._pending:
            return
        data = self._chunk[: self._pending_size]
        compressed = lz4.frame.compress(data)
        start_time = min(start for _, _, start, _ in self._pending)
        end_time = max(end for _, _, _, end in self._pending)
        # the Chunk record as mcap.records.Chunk.write frames it, with its compressed bytes written
        # straight to the stream rather than copied through a RecordBuilder
        compression = COMPRESSION.encode()
        fields = struct.pack("<QQQII", start_time, end_time, len(data), zlib.crc32(data), len(compression))
        fields += compression + struct.pack("<Q", len(compressed))
        chunk_offset = self._stream.tell()
        self._stream.write(struct.pack("<BQ", Opcode.CHUNK, len(fields) + len(compressed)) + fields)
        self._stream.write(compressed)
        index_start = self._stream.tell()
        entries_of: dict[int, list[np.ndarray]] = {}  # channels in first-seen order, entries in chunk order
        for channel_id, entries, _, _ in self._pending:
            entries_of.setdefault(channel_id, []).append(entries)
        index_offsets = {}
        for channel_id, pieces in entries_of.items():
            entries = pieces[0] if len(pieces) == 1 else np.concatenate(pieces)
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
        offset, record = self._write_record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))
        self._metadata_count += 1

    def add_attachment(self, name: str, data: bytes, media_type: str, log_time_ns: int, create_time_ns: int) -> None:
        attachment = Attachment(
            create_time=create_time_ns, log_time=log_time_ns, name=name, media_type=media_type, data=data
        )
        offset, record = self._write_record(attachment)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=len(record),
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
        groups = (  # schemas and channels: the bytes written in the data section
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
                if isinstance(record, bytes):
                    builder.write(record)
                else:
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
