"""MCAP chunk compression for human motion: zstd levels and lz4 at several chunk sizes [frames/CPU s, size].

    python benchmarks/mcap_compression.py [--dir ../shared/data/lafan1] [--repeat 5] [--json FILE]

The chunks are the toolkit's own: every real LAFAN1 clip's message records as ``human.mcap``
holds them (:class:`crossbfm.datasets.mcap_file.MessageRecords`), cut into ``chunk_size`` pieces.
Each codec compresses every chunk and decompresses it again, on one core in this process, median
of ``--repeat`` rounds per codec. The table gives per CPU second compression and decompression
rates, and the compressed size as a share of the records (``crc32 only`` is no compression: the
CRC every chunk carries, the floor of any codec). This is the measurement behind
:data:`crossbfm.datasets.mcap_file.COMPRESSION` (lz4, as ``mcap.writer`` writes it).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import zlib
from pathlib import Path

import lz4.frame
import numpy as np
import zstandard

from crossbfm.datasets.bvh import bvh_to_motion, parse_bvh
from crossbfm.datasets.human_mcap import HUMAN_FRAME, frame_arrays, frame_log_time_ns
from crossbfm.datasets.mcap_file import MessageRecords
from crossbfm.datasets.mcap_io import DEFAULT_CHUNK_SIZE
from crossbfm.datasets.mcap_schema import encode_table
from crossbfm.paths import shared_dir

CHUNK_SIZES = (1 << 18, DEFAULT_CHUNK_SIZE, 1 << 22)
_ZSTD = zstandard.ZstdDecompressor()
CODECS = {
    # name: (compress, decompress)
    "zstd level 3 (before)": (zstandard.ZstdCompressor(level=3).compress, _ZSTD.decompress),
    "zstd level 1": (zstandard.ZstdCompressor(level=1).compress, _ZSTD.decompress),
    "zstd level -1": (zstandard.ZstdCompressor(level=-1).compress, _ZSTD.decompress),
    "lz4 (mcap.writer's)": (lz4.frame.compress, lz4.frame.decompress),
    "crc32 only": (None, None),
}


def clip_records(folder: Path) -> tuple[list[np.ndarray], int]:
    """Every clip's concatenated message records, and the number of frames."""
    files = sorted(folder.glob("*.bvh"))
    if not files:
        raise SystemExit(f"no BVH files in {folder} (set CROSSBFM_SHARED or pass --dir)")
    records, frames = [], 0
    for path in files:
        motion = bvh_to_motion(parse_bvh(path.read_bytes(), str(path)), path.stem)
        blocks = encode_table(HUMAN_FRAME, motion.num_frames, frame_arrays(motion))
        log_time_ns = frame_log_time_ns(motion.frame_indices, motion.fps)
        laid_out = MessageRecords(1, np.arange(motion.num_frames), log_time_ns, blocks)
        records.append(np.empty(int(laid_out.lengths.sum()), np.uint8))
        laid_out.write_into(0, motion.num_frames, records[-1])
        frames += motion.num_frames
    return records, frames


def run(folder: Path, repeat: int) -> dict:
    records, frames = clip_records(folder)
    total = sum(r.size for r in records)
    rows = []
    for chunk_size in CHUNK_SIZES:
        chunks = [memoryview(r)[i : i + chunk_size] for r in records for i in range(0, r.size, chunk_size)]
        for name, (compress, decompress) in CODECS.items():
            compress_s, decompress_s, size = [], [], total
            for _ in range(repeat):
                start = time.process_time()
                compressed = [compress(c) for c in chunks] if compress else [zlib.crc32(c) for c in chunks]
                compress_s.append(time.process_time() - start)
                if decompress:
                    size = sum(len(c) for c in compressed)
                    start = time.process_time()
                    for c in compressed:
                        decompress(c)  # both codecs store the content size in their frames
                    decompress_s.append(time.process_time() - start)
            rows.append(
                {
                    "codec": name,
                    "chunk_size": chunk_size,
                    "compress_frames_per_cpu_s": frames / statistics.median(compress_s),
                    "decompress_frames_per_cpu_s": frames / statistics.median(decompress_s) if decompress_s else None,
                    "size_share": size / total,
                }
            )
    return {
        "frames": frames,
        "records_megabytes": total / 1e6,
        "repeat": repeat,
        "load_average_1min": os.getloadavg()[0],
        "rows": rows,
    }


def print_table(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(
        title=f"MCAP chunk compression, {result['frames']} LAFAN1 frames ({result['records_megabytes']:.1f} MB of "
        f"records), one core, median of {result['repeat']} (load avg {result['load_average_1min']:.1f})"
    )
    for column in ("chunk", "codec", "compress, frames / CPU s", "decompress, frames / CPU s", "size / records"):
        table.add_column(column, justify="left" if column in ("chunk", "codec") else "right")
    for row in result["rows"]:
        decompress = row["decompress_frames_per_cpu_s"]
        table.add_row(
            f"{row['chunk_size'] >> 10} KiB",
            row["codec"],
            f"{row['compress_frames_per_cpu_s']:,.0f}",
            "" if decompress is None else f"{decompress:,.0f}",
            f"{row['size_share']:.3f}",
        )
    Console(width=150).print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=shared_dir() / "data" / "lafan1")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = parser.parse_args()
    result = run(args.dir, args.repeat)
    print_table(result)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
