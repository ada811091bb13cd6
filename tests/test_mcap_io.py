"""The generic MCAP layer: round trips, indexed time ranges, self-description, determinism, corruption."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from crossbfm.datasets.human_mcap import HUMAN_FRAME
from crossbfm.datasets.mcap_io import Field, McapReader, McapWriter, MessageType
from crossbfm.errors import InputError

LATENT = MessageType(
    "crossbfm.test.LatentFrame",
    (
        Field("frame", "int64"),
        Field("z", "float", repeated=True),
        Field("qpos", "double", repeated=True),
        Field("robot", "string"),
    ),
)
NUM = 600
FPS = 50.0


def _write(path: Path, chunk_size: int = 1 << 14) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    data = {
        "frame": np.arange(NUM),
        "z": rng.normal(size=(NUM, 256)).astype(np.float32),
        "qpos": rng.normal(size=(NUM, 36)),
    }
    with McapWriter(path, chunk_size=chunk_size) as out:
        out.add_channel("/latent", LATENT, {"robot": "g1"})
        out.add_channel("/other", LATENT)
        out.write_frames("/latent", np.round(data["frame"] * 1e9 / FPS).astype(np.int64), **data)
        out.write("/other", 5, {"frame": 7, "robot": "h1", "qpos": [1.0, 2.0]})
        out.add_metadata("clip", {"name": "walk1_subject1", "fps": "50"})
        out.add_attachment("notes.txt", b"hello", "text/plain")
    return data


def test_round_trip_and_records(tmp_path: Path):
    path = tmp_path / "a.mcap"
    data = _write(path)
    with McapReader(path) as mcap_in:
        assert mcap_in.topics == {"/latent": "crossbfm.test.LatentFrame", "/other": "crossbfm.test.LatentFrame"}
        assert mcap_in.message_count("/latent") == NUM
        assert mcap_in.channel_metadata("/latent") == {"robot": "g1"}
        arrays = mcap_in.read_arrays("/latent")
        assert np.array_equal(arrays["frame"], data["frame"])
        assert np.array_equal(arrays["z"].astype(np.float32), data["z"])
        assert np.array_equal(arrays["qpos"], data["qpos"])
        other = list(mcap_in.iter_messages("/other"))
        assert other[0][0] == 5 and other[0][1].robot == "h1" and list(other[0][1].qpos) == [1.0, 2.0]
        assert mcap_in.metadata("clip") == {"fps": "50", "name": "walk1_subject1"}
        assert mcap_in.attachment("notes.txt") == b"hello"
        with pytest.raises(InputError, match="no channel '/missing'.*'/latent'"):
            mcap_in.read_arrays("/missing")
        with pytest.raises(InputError, match="no metadata record 'nope'"):
            mcap_in.metadata("nope")


def test_time_range_reads_only_needed_chunks(tmp_path: Path):
    path = tmp_path / "a.mcap"
    _write(path)
    with McapReader(path) as mcap_in:
        start_ns, end_ns = round(2.0 * 1e9), round(3.0 * 1e9)
        arrays = mcap_in.read_arrays("/latent", start_ns, end_ns, fields=("frame",))
        assert list(arrays) == ["log_time_ns", "frame"]
        assert arrays["frame"][0] == 100 and arrays["frame"][-1] == 149  # [start, end)
        chunks = mcap_in._summary.chunk_indexes
        assert len(chunks) > 10
        overlapping = [c for c in chunks if c.message_start_time < end_ns and c.message_end_time >= start_ns]
        assert len(overlapping) < len(chunks) / 3  # the index really narrows the read


def test_deterministic_bytes(tmp_path: Path):
    _write(tmp_path / "a.mcap")
    _write(tmp_path / "b.mcap")
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    assert b"crossbfm" in (tmp_path / "a.mcap").read_bytes()[:64]  # fixed library string, no version


def test_decodes_without_our_types(tmp_path: Path):
    """A reader that knows only the file: the schema record's FileDescriptorSet is enough."""
    from google.protobuf import descriptor_pb2
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path = tmp_path / "a.mcap"
    data = _write(path)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        schema, _, _, message = next(iter(reader.iter_decoded_messages(topics=["/latent"])))
        assert schema.encoding == "protobuf" and schema.name == "crossbfm.test.LatentFrame"
        descriptors = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        assert [f.name for f in descriptors.file[0].message_type[0].field] == ["frame", "z", "qpos", "robot"]
        assert np.allclose(list(message.qpos), data["qpos"][0])


def test_proto_text_next_to_module_is_in_sync():
    proto = Path(__file__).parents[1] / "crossbfm" / "datasets" / "human_motion.proto"
    assert proto.read_text().split("\n", 1)[1] == HUMAN_FRAME.proto_text()
    assert "repeated double joint_pos_w = 5;" in HUMAN_FRAME.proto_text()


def test_failed_write_leaves_no_file(tmp_path: Path):
    path = tmp_path / "a.mcap"
    with pytest.raises(ValueError, match="no channel '/nope'"), McapWriter(path) as out:
        out.add_channel("/latent", LATENT)
        out.write("/nope", 0, {})
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="has no fields"):
        LATENT.make(unknown=1)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "flip"])
def test_corrupt_file_raises_input_error(tmp_path: Path, damage: str):
    path = tmp_path / "a.mcap"
    _write(path)
    raw = bytearray(path.read_bytes())
    if damage == "truncate":
        raw = raw[: len(raw) // 2]
    elif damage == "garbage":
        raw = bytearray(b"not an mcap file at all" * 10)
    else:
        raw[len(raw) // 3 : len(raw) // 3 + 64] = bytes(64)  # zero a stretch inside a compressed chunk
    path.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="a.mcap"):
        with McapReader(path) as mcap_in:
            mcap_in.read_arrays("/latent")


def test_fast_row_encoder_matches_protobuf_serializer():
    from crossbfm.datasets.mcap_file import MessageRecords
    from crossbfm.datasets.mcap_io import encode_table

    kinds = MessageType(
        "crossbfm.test.Kinds",
        (
            Field("frame", "int64"),
            Field("t", "double"),
            Field("z", "float", repeated=True),
            Field("q", "double", repeated=True),
            Field("flag", "bool"),
            Field("count", "uint32"),
            Field("f", "float"),
        ),
    )
    rng = np.random.default_rng(0)
    n = 40
    arrays = {
        "frame": np.r_[0, -5, 3, 2**40, np.arange(n - 4)],
        "t": np.r_[0.0, -0.0, rng.normal(size=n - 2)],
        "z": rng.normal(size=(n, 5)),
        "q": np.r_[np.zeros((1, 3)), rng.normal(size=(n - 1, 3))],
        "flag": np.arange(n) % 2 == 0,
        "count": np.arange(n),
        "f": np.r_[0.0, rng.normal(size=n - 1)],
    }
    blocks = encode_table(kinds, n, arrays)
    laid_out = MessageRecords(1, np.arange(n), np.arange(n) * 7, blocks)
    offsets = np.r_[0, np.cumsum(laid_out.lengths)]
    records = np.empty(offsets[-1], np.uint8)
    laid_out.write_into(0, n, records)
    split = np.empty(offsets[-1], np.uint8)  # written in two ranges that cut runs: the same bytes
    laid_out.write_into(0, 2, split[: offsets[2]])
    laid_out.write_into(2, n, split[offsets[2] :])
    assert split.tobytes() == records.tobytes()
    for i in range(n):
        reference = kinds.make(**{k: v[i] for k, v in arrays.items()}).SerializeToString(deterministic=True)
        message = b"".join(cells[i][np.broadcast_to(keep, cells.shape)[i]].tobytes() for cells, keep in blocks)
        assert message == reference, i
        record = records[offsets[i] : offsets[i + 1]].tobytes()
        assert record[31:] == reference, i  # the MCAP record holds the same bytes
    assert encode_table(LATENT, 1, {"robot": np.array(["g1"])}) is None  # strings take the protobuf path


def test_records_past_the_chunk_size_and_channels_sharing_a_chunk(tmp_path: Path):
    """Records longer than a chunk each close their chunk; a short one of another channel shares
    the next; rows of a wider array (not contiguous) are written as their values."""
    from mcap.reader import make_reader

    rng = np.random.default_rng(5)
    wide = rng.normal(size=(5, 80))
    path = tmp_path / "a.mcap"
    with McapWriter(path, chunk_size=256) as out:  # every /latent record is ~1.1 KiB
        out.add_channel("/latent", LATENT)
        out.add_channel("/other", LATENT)
        z = rng.normal(size=(5, 256)).astype(np.float32)
        out.write_frames("/latent", np.arange(3), frame=np.arange(3), z=z[:3], qpos=wide[:3, ::2])
        out.write("/other", 3, {"frame": 9, "qpos": [1.0]})
        out.write_frames("/latent", np.arange(3, 5), frame=np.arange(3, 5), z=z[3:], qpos=wide[3:, ::2])
    with open(path, "rb") as f:
        reader = make_reader(f)
        chunks = sorted(reader.get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
        messages = [(c.topic, m.log_time, m.sequence) for _, c, m in reader.iter_messages()]
    assert [len(c.message_index_offsets) for c in chunks] == [1, 1, 1, 2, 1]
    assert [(c.message_start_time, c.message_end_time) for c in chunks] == [(0, 0), (1, 1), (2, 2), (3, 3), (4, 4)]
    assert messages == [
        ("/latent", 0, 0),
        ("/latent", 1, 1),
        ("/latent", 2, 2),
        ("/other", 3, 0),
        ("/latent", 3, 3),
        ("/latent", 4, 4),
    ]
    with McapReader(path) as mcap_in:
        arrays = mcap_in.read_arrays("/latent")
    np.testing.assert_array_equal(arrays["qpos"], wide[:, ::2])
    np.testing.assert_array_equal(arrays["z"], z)


def test_a_table_of_no_rows_writes_a_channel_without_messages(tmp_path: Path):
    """``write_frames`` with zero rows (repeated fields of shape ``(0, n)``) by the fast encoder and
    by the protobuf path (a string field) leaves the channel empty, and the file reads."""
    path = tmp_path / "a.mcap"
    with McapWriter(path) as out:
        out.add_channel("/latent", LATENT)
        out.add_channel("/named", LATENT)
        out.write_frames(
            "/latent", np.zeros(0, np.int64), frame=np.zeros(0, np.int64), z=np.zeros((0, 256)), qpos=np.zeros((0, 3))
        )
        out.write_frames("/named", np.zeros(0, np.int64), robot=np.zeros(0, str), qpos=np.zeros((0, 3)))
        out.write_frames("/latent", np.array([7]), frame=np.array([7]), z=np.ones((1, 256)), qpos=np.ones((1, 3)))
    with McapReader(path) as mcap_in:
        assert mcap_in.message_count("/named") == 0
        assert mcap_in.read_arrays("/named")["log_time_ns"].shape == (0,)
        arrays = mcap_in.read_arrays("/latent")
    assert arrays["log_time_ns"].tolist() == [7] and arrays["qpos"].tolist() == [[1.0, 1.0, 1.0]]


def test_message_index_entries_point_at_their_records(tmp_path: Path):
    """Chunks shared by pieces of several calls and channels, log times out of order: each chunk's
    message index of a channel lists that channel's records in chunk order as (log time, offset of
    the record in the decompressed chunk), and the chunk holds its records' time range."""
    import struct

    import lz4.frame
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader

    rng = np.random.default_rng(7)
    path = tmp_path / "a.mcap"
    with McapWriter(path, chunk_size=3000) as out:  # a /latent record is ~1.1 KiB: 2-3 per chunk
        out.add_channel("/latent", LATENT)
        out.add_channel("/other", LATENT)
        for call in range(4):
            times = rng.permutation(100)[:5] + 100 * call
            out.write_frames("/latent", times, frame=times, z=rng.normal(size=(5, 256)).astype(np.float32))
            out.write_frames("/other", times[:2] + 1, frame=times[:2], qpos=rng.normal(size=(2, 3)))
    with open(path, "rb") as f:
        records = list(StreamReader(f, emit_chunks=True, validate_crcs=True).records)
    indexes_of_chunk: list[dict[int, list[tuple[int, int]]]] = []
    walked = []  # per chunk: (channel, log time, offset) of each record, read from its bytes
    for record in records:
        if isinstance(record, Chunk):
            data = lz4.frame.decompress(record.data)
            offset, chunk_records = 0, []
            while offset < len(data):
                opcode, length, channel, _, log_time = struct.unpack_from("<BQHIQ", data, offset)
                assert opcode == 0x05
                chunk_records.append((channel, log_time, offset))
                offset += 9 + length
            assert (record.message_start_time, record.message_end_time) == (
                min(t for _, t, _ in chunk_records),
                max(t for _, t, _ in chunk_records),
            )
            walked.append(chunk_records)
            indexes_of_chunk.append({})
        elif isinstance(record, MessageIndex):
            indexes_of_chunk[-1][record.channel_id] = list(record.records)
    assert sum(len(c) for c in walked) == 4 * (5 + 2)
    assert any(len({c for c, _, _ in chunk}) == 2 for chunk in walked)  # channels sharing a chunk
    for chunk_records, indexes in zip(walked, indexes_of_chunk, strict=True):
        channels = list(dict.fromkeys(c for c, _, _ in chunk_records))
        assert list(indexes) == channels  # first-seen order
        for channel in channels:
            assert indexes[channel] == [(t, o) for c, t, o in chunk_records if c == channel]


def test_read_arrays_field_selection(tmp_path: Path):
    path = tmp_path / "a.mcap"
    _write(path)
    with McapReader(path) as mcap_in:
        times = mcap_in.read_arrays("/latent", fields=())
        assert list(times) == ["log_time_ns"] and len(times["log_time_ns"]) == NUM
        assert np.array_equal(times["log_time_ns"], mcap_in.read_arrays("/latent")["log_time_ns"])
        empty = mcap_in.read_arrays("/latent", start_ns=10**15, fields=("qpos",))
        assert empty["qpos"].shape == (0,) and empty["log_time_ns"].shape == (0,)
        with pytest.raises(InputError, match=r"no fields \['nope'\]"):
            mcap_in.read_arrays("/latent", fields=("qpos", "nope"))


def test_same_messages_index_and_statistics_as_the_mcap_package_writer(tmp_path: Path):
    """Our columnar writer against ``mcap.writer.Writer`` given the same messages one at a time."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    ours = tmp_path / "a.mcap"
    _write(ours, chunk_size=1 << 12)
    with open(ours, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data) for _, c, m in reader.iter_messages()]
    theirs = tmp_path / "b.mcap"
    with open(theirs, "wb") as f:
        writer = Writer(f, chunk_size=1 << 12, compression=CompressionType.ZSTD)
        writer.start(profile="crossbfm", library="crossbfm")
        for schema in summary.schemas.values():
            writer.register_schema(name=schema.name, encoding=schema.encoding, data=schema.data)
        for channel in summary.channels.values():
            writer.register_channel(channel.topic, channel.message_encoding, channel.schema_id, dict(channel.metadata))
        topics = {c.topic: c.id for c in summary.channels.values()}
        for topic, log_time, publish_time, sequence, data in messages:
            writer.add_message(topics[topic], log_time, data, publish_time, sequence)
        writer.finish()
    with open(theirs, "rb") as f:
        reference = make_reader(f).get_summary()
        f.seek(0)
        assert [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in make_reader(f).iter_messages()] == [
            (t, lt, s, d) for t, lt, _, s, d in messages
        ]
    assert len(messages) == NUM + 1 and all(lt == pt for _, lt, pt, _, _ in messages)
    assert [m[3] for m in messages if m[0] == "/latent"] == list(range(NUM))  # sequence numbers per channel
    ours_stats, their_stats = summary.statistics, reference.statistics
    assert dict(ours_stats.channel_message_counts) == dict(their_stats.channel_message_counts)
    for name in ("message_count", "message_start_time", "message_end_time", "schema_count", "channel_count"):
        assert getattr(ours_stats, name) == getattr(their_stats, name), name
    assert ours_stats.chunk_count == len(summary.chunk_indexes) > 10
    # every chunk's message index points at its messages: a time-range read through the index
    with open(ours, "rb") as f:
        ranged = [m.log_time for _, _, m in make_reader(f).iter_messages(starting_at=10**9, ending_before=2 * 10**9)]
    assert ranged == [t for _, t, _, _, _ in messages if 10**9 <= t < 2 * 10**9]
    with open(ours, "rb") as f:  # CRCs of chunks and summary check out, records parse in order
        records = list(StreamReader(f, validate_crcs=True).records)
    assert type(records[0]).__name__ == "Header" and type(records[-1]).__name__ == "Footer"
