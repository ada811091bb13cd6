"""Ingest throughput on real LAFAN1 clips: parse, FK and MCAP write [frames/s], against the ``bvh`` package.

    python benchmarks/ingest.py [--dir ../shared/data/lafan1] [--repeat 5] [--before REV] [--json FILE]

Every step runs on one core in this process. Each clip is timed in ``--repeat`` rounds after one
warm-up unit and one warm-up peer write (lazy imports); a round runs every step once, one after
the other, starting one step later each round, so load that comes and goes on a shared machine
reaches all of them alike, and each step's time is its median over the rounds. (A rotation moves
each step's place in the round, not its predecessor: step ``k`` follows step ``k - 1`` in every
round but the one it starts: the MCAP write follows FK, the raw peer the other raw peer.) Rates are given per CPU second of this process (the per-core figure, robust to other
load) and per wall second. The peer is the PyPI ``bvh`` package (0.3) doing the same parse:
building its tree and turning every frame's values into a float array (it does no FK, so the
ratio is generous to it; timed once per clip: it is ~20x slower than ours). Targets (issues 3 and 18): parse + FK >= 100k frames/s per core and
>= 5x the ``bvh`` package; end to end >= 60k. The machine's load average is printed because
timings on a shared machine move with it.

MCAP write (issue 18: >= 80 % of raw mcap speed, one message per frame) is set against runs of
the ``mcap`` package's own ``Writer`` that write the rest of a ``human.mcap`` as ours does
(channel metadata, the clip and skeleton metadata records, a temporary name renamed on close) with
the toolkit's chunk size and compression (lz4, :mod:`crossbfm.datasets.mcap_file`): one
``add_message`` per frame on the same protobuf payloads (the toolkit's write path before issue 18,
less its encoding), and "raw mcap", the package's byte rate once no per-message work is left
(compression, CRC, indexes and file writes): one message per chunk holding exactly the
uncompressed bytes of each of our file's chunks (every frame's message record: the payload and
its 31-byte framing, which the one-message-per-frame file must compress too). The payloads-only
raw run (one message per chunk of the payloads alone, the target's reference before) is printed
beside it. The peers' messages are taken from our file (decompressed chunks, message payloads)
before the rounds: a peer's time is the ``mcap`` package's work alone, no joining or slicing of
its input.

End to end is the ingest stage's own clip unit (read, sha256, parse, FK, retargetability check,
MCAP write). ``--before REV`` also runs the toolkit's steps of git revision ``REV`` (exported to a
temporary folder, run by this same script in a subprocess, one after the other on this machine)
and prints before / after side by side, with whether every clip's ``human.mcap`` holds the same
messages and is the same file.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import lz4.frame
import numpy as np

from crossbfm.datasets.bvh import bvh_to_motion, parse_bvh
from crossbfm.datasets.catalog import ClipInfo
from crossbfm.datasets.human_mcap import write_human_motion
from crossbfm.paths import shared_dir
from crossbfm.stages.ingest import MOTION_FILE, IngestParams, IngestStage

LAFAN1_TOTAL_FRAMES = 496_672


def _timed(fn) -> tuple[float, float, object]:
    """Wall time and CPU time of this process [s] of one call, and its result."""
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    result = fn()
    return time.perf_counter() - start_wall, time.process_time() - start_cpu, result


def _median_rounds(steps: dict, repeat: int) -> dict[str, tuple[float, float]]:
    """``{step: (median wall time, median CPU time)}`` [s] over ``repeat`` rounds, each round
    running every step once; round ``r`` starts at step ``r`` (mod the step count), so a step's
    place in the round changes from round to round."""
    names = list(steps)
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in names}
    for round_index in range(repeat):
        shift = round_index % len(names)
        for name in names[shift:] + names[:shift]:
            times[name].append(_timed(steps[name])[:2])
    return {name: tuple(statistics.median(t[k] for t in times[name]) for k in (0, 1)) for name in names}


def _messages_sha256(path: Path) -> str:
    """sha256 of every message's payload in file order: what a change of compression keeps."""
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        return hashlib.sha256(
            b"".join(message.data for _, _, message in make_reader(stream).iter_messages())
        ).hexdigest()


def _bvh_package_parse(raw: bytes) -> np.ndarray:
    import bvh

    return np.array(bvh.Bvh(raw.decode()).frames, dtype=np.float64)


def _file_contents(path: Path) -> tuple[list[bytes], list[bytes]]:
    """The uncompressed bytes of every chunk of the MCAP file at ``path`` (its message records,
    framing included) and every message's payload, in file order: what the raw peers write."""
    from mcap.reader import make_reader
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from crossbfm.datasets.mcap_file import COMPRESSION

    with open(path, "rb") as stream:
        chunks = [record for record in StreamReader(stream, emit_chunks=True).records if isinstance(record, Chunk)]
        assert all(chunk.compression == COMPRESSION for chunk in chunks), path
        stream.seek(0)
        payloads = [bytes(message.data) for _, _, message in make_reader(stream).iter_messages()]
    return [lz4.frame.decompress(chunk.data) for chunk in chunks], payloads


def _mcap_package_write(path: Path, motion, info: ClipInfo, messages: list[bytes]) -> None:
    """The ``mcap`` package's Writer writing ``messages`` with the toolkit's chunk size and
    compression, and the rest of a ``human.mcap``: channel and clip / skeleton metadata records,
    written to a temporary name and renamed (as :func:`write_human_motion` does)."""
    from mcap.writer import CompressionType, Writer

    from crossbfm.datasets.human_mcap import HUMAN_FRAME, MOTION_TOPIC
    from crossbfm.datasets.mcap_file import COMPRESSION
    from crossbfm.datasets.mcap_io import DEFAULT_CHUNK_SIZE

    tmp_path = path.with_name(f".{path.name}.tmp")
    with open(tmp_path, "wb") as stream:
        writer = Writer(stream, chunk_size=DEFAULT_CHUNK_SIZE, compression=CompressionType[COMPRESSION.upper()])
        writer.start(profile="crossbfm", library="crossbfm")
        schema = writer.register_schema(name=HUMAN_FRAME.full_name, encoding="protobuf", data=HUMAN_FRAME.schema_bytes)
        channel = writer.register_channel(
            topic=MOTION_TOPIC,
            message_encoding="protobuf",
            schema_id=schema,
            metadata={"clip": motion.clip, "fps": repr(motion.fps)},
        )
        for i, data in enumerate(messages):
            writer.add_message(channel_id=channel, log_time=i, data=data, publish_time=i, sequence=i)
        writer.add_metadata("crossbfm.clip", {k: str(v) for k, v in info.to_json().items()})
        writer.add_metadata("crossbfm.skeleton", {k: json.dumps(v) for k, v in motion.skeleton.to_json().items()})
        writer.finish()
    os.replace(tmp_path, path)


def _clip_info(path: Path, motion) -> ClipInfo:
    return ClipInfo(path.stem, "x", 1, 1, motion.fps, motion.num_frames, motion.duration_s, "lafan", path.name, "")


def _chunk_pieces(data: bytes) -> list[bytes]:
    """``data`` cut into pieces of the toolkit's chunk size: one message per chunk."""
    from crossbfm.datasets.mcap_io import DEFAULT_CHUNK_SIZE

    return [data[i : i + DEFAULT_CHUNK_SIZE] for i in range(0, len(data), DEFAULT_CHUNK_SIZE)]


TOOLKIT_STEPS = ("parse", "fk", "mcap_write", "ingest_unit")
PEER_STEPS = ("mcap_package_per_frame", "mcap_package_raw_payloads", "mcap_package_raw", "bvh_package_parse")


def _clip_files(folder: Path) -> list[Path]:
    files = sorted(folder.glob("*.bvh"))
    if not files:
        raise SystemExit(f"no BVH files in {folder} (set CROSSBFM_SHARED or pass --dir)")
    return files


def run(folder: Path, repeat: int, with_peers: bool = True) -> dict:
    files = _clip_files(folder)
    steps = TOOLKIT_STEPS + (PEER_STEPS if with_peers else ())
    wall = dict.fromkeys(steps, 0.0)
    cpu = dict.fromkeys(steps, 0.0)
    frames = payload_bytes = 0
    artifact_sha256, messages_sha256 = {}, {}
    params = IngestParams(source="lafan", lafan_dir=str(folder))
    with tempfile.TemporaryDirectory() as tmp:
        IngestStage._ingest_clip(params, files[0].stem, files[0], files[0].name, Path(tmp))  # warm-up: lazy imports
        if with_peers:  # and the peers' (mcap.writer)
            warm_up = bvh_to_motion(parse_bvh(files[0].read_bytes(), str(files[0])), files[0].stem)
            _mcap_package_write(Path(tmp) / "peer.mcap", warm_up, _clip_info(files[0], warm_up), [b"warm-up"])
        for path in files:
            raw = path.read_bytes()
            parsed = parse_bvh(raw, str(path))
            motion = bvh_to_motion(parsed, path.stem)
            info = _clip_info(path, motion)
            unit_dir = Path(tmp) / path.stem
            unit_dir.mkdir()
            clip_steps = {
                "parse": lambda raw=raw, p=path: parse_bvh(raw, str(p)),
                "fk": lambda b=parsed, p=path: bvh_to_motion(b, p.stem),
                "mcap_write": lambda m=motion, i=info, t=Path(tmp) / "human.mcap": write_human_motion(t, m, i),
                "ingest_unit": lambda p=path, d=unit_dir: IngestStage._ingest_clip(params, p.stem, p, p.name, d),
            }
            if with_peers:
                # the peers' messages are made here, untimed: each peer times the mcap package's work only
                write_human_motion(Path(tmp) / "human.mcap", motion, info)
                chunk_records, payloads = _file_contents(Path(tmp) / "human.mcap")
                payload_bytes += sum(len(p) for p in payloads)
                peer_file = Path(tmp) / "peer.mcap"

                def peer(messages, m=motion, i=info, t=peer_file):
                    return lambda: _mcap_package_write(t, m, i, messages)

                clip_steps["mcap_package_per_frame"] = peer(payloads)
                clip_steps["mcap_package_raw_payloads"] = peer(_chunk_pieces(b"".join(payloads)))
                clip_steps["mcap_package_raw"] = peer(chunk_records)
            timings = _median_rounds(clip_steps, repeat)
            if with_peers:  # one run: ~20x slower than ours, its noise changes no conclusion
                *timings["bvh_package_parse"], peer = _timed(lambda raw=raw: _bvh_package_parse(raw))
                assert np.allclose(peer, parsed.values), path  # both parsed the same numbers
            artifact = unit_dir / MOTION_FILE
            artifact_sha256[path.stem] = hashlib.sha256(artifact.read_bytes()).hexdigest()
            messages_sha256[path.stem] = _messages_sha256(artifact)
            for step, (w, c) in timings.items():
                wall[step] += w
                cpu[step] += c
            frames += motion.num_frames

    def rates(seconds: dict) -> dict:
        out = {k: frames / v for k, v in seconds.items()}
        out["parse_fk"] = frames / (seconds["parse"] + seconds["fk"])
        out["parse_fk_mcap"] = frames / (seconds["parse"] + seconds["fk"] + seconds["mcap_write"])
        return out

    fps_cpu, fps_wall = rates(cpu), rates(wall)
    result = {
        "clips": len(files),
        "frames": frames,
        "repeat": repeat,
        "load_average_1min": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
        "cpu_seconds": cpu,
        "wall_seconds": wall,
        "frames_per_cpu_s": fps_cpu,
        "frames_per_wall_s": fps_wall,
        "artifact_sha256": artifact_sha256,
        "messages_sha256": messages_sha256,
        "lafan1_full_ingest_s_on_2_cores": LAFAN1_TOTAL_FRAMES / (2 * fps_cpu["ingest_unit"]),
    }
    if with_peers:
        result["payload_megabytes"] = payload_bytes / 1e6
        result["payload_megabytes_per_cpu_s"] = {
            k: payload_bytes / 1e6 / cpu[k]
            for k in ("mcap_write", "mcap_package_per_frame", "mcap_package_raw_payloads", "mcap_package_raw")
        }
        result["ratio_mcap_write_vs_raw_mcap"] = fps_cpu["mcap_write"] / fps_cpu["mcap_package_raw"]
        result["ratio_mcap_write_vs_raw_mcap_payloads"] = fps_cpu["mcap_write"] / fps_cpu["mcap_package_raw_payloads"]
        result["ratio_mcap_write_vs_mcap_per_frame"] = fps_cpu["mcap_write"] / fps_cpu["mcap_package_per_frame"]
        result["ratio_parse_fk_vs_bvh_package"] = fps_cpu["parse_fk"] / fps_cpu["bvh_package_parse"]
        result["ratio_parse_vs_bvh_package"] = fps_cpu["parse"] / fps_cpu["bvh_package_parse"]
    return result


def run_revision(revision: str, folder: Path, repeat: int) -> dict:
    """This benchmark's toolkit steps on the ``crossbfm`` package of git revision ``revision``."""
    repo = Path(__file__).resolve().parents[1]
    archive = subprocess.run(
        ["git", "-C", str(repo), "archive", "--format=tar", revision, "crossbfm"], capture_output=True, check=False
    )
    if archive.returncode != 0:
        raise SystemExit(f"--before {revision}: git archive failed: {archive.stderr.decode().strip()}")
    with tempfile.TemporaryDirectory() as tmp:
        with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
            tar.extractall(tmp, filter="data")
        out = Path(tmp) / "result.json"
        env = {**os.environ, "PYTHONPATH": tmp}
        command = [sys.executable, __file__, "--dir", str(folder), "--repeat", str(repeat), "--json", str(out)]
        subprocess.run(command + ["--toolkit-only"], env=env, check=True, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())


def print_table(result: dict, before: dict | None = None) -> None:
    from rich.console import Console
    from rich.table import Table

    fps, fps_wall = result["frames_per_cpu_s"], result["frames_per_wall_s"]
    peer = fps["bvh_package_parse"]
    title = (
        f"ingest on {result['clips']} LAFAN1 clips, {result['frames']} frames, one core, median of {result['repeat']} "
        f"(load avg {result['load_average_1min']:.1f} on {result['cpu_count']} cpus"
    )
    title += f"; before: {before['load_average_1min']:.1f})" if before else ")"
    table = Table(title=title)
    columns = ["step", "frames / CPU s", "vs bvh package", "frames / wall s"]
    if before:
        columns[1:1] = ["before, frames / CPU s", "after / before"]
    for column in columns:
        table.add_column(column, justify="right" if column != "step" else "left")
    rows = [
        ("crossbfm parse", "parse"),
        ("crossbfm FK (Euler -> quats, Z-up world)", "fk"),
        ("crossbfm parse + FK", "parse_fk"),
        ("crossbfm MCAP write (one message per frame)", "mcap_write"),
        ("mcap Writer, add_message per frame, same chunks (peer)", "mcap_package_per_frame"),
        ("mcap Writer, raw: payloads only, one message per chunk (peer)", "mcap_package_raw_payloads"),
        ("mcap Writer, raw: the same chunk bytes, one message per chunk (peer)", "mcap_package_raw"),
        ("crossbfm parse + FK + MCAP", "parse_fk_mcap"),
        ("crossbfm ingest unit (read, sha256, parse, FK, MCAP)", "ingest_unit"),
        ("bvh 0.3 parse (peer)", "bvh_package_parse"),
    ]
    for name, key in rows:
        cells = [f"{fps[key]:,.0f}", f"{fps[key] / peer:.1f}x", f"{fps_wall[key]:,.0f}"]
        if before:
            old = before["frames_per_cpu_s"].get(key)
            cells[0:0] = [f"{old:,.0f}", f"{fps[key] / old:.2f}x"] if old else ["", ""]
        table.add_row(name, *cells)
    console = Console(width=150)
    console.print(table)
    mb = result["payload_megabytes_per_cpu_s"]
    console.print(
        f"MCAP payload MB/CPU s: crossbfm {mb['mcap_write']:.0f}, mcap per frame {mb['mcap_package_per_frame']:.0f}, "
        f"raw mcap on the same chunk bytes {mb['mcap_package_raw']:.0f}, on the payloads only "
        f"{mb['mcap_package_raw_payloads']:.0f}; crossbfm / raw = {result['ratio_mcap_write_vs_raw_mcap']:.2f} "
        f"(target >= 0.8; against the payloads only: {result['ratio_mcap_write_vs_raw_mcap_payloads']:.2f}), "
        f"crossbfm / per frame = {result['ratio_mcap_write_vs_mcap_per_frame']:.2f}"
    )
    if before:
        same_files = sum(result["artifact_sha256"][c] == h for c, h in before["artifact_sha256"].items())
        same_messages = sum(result["messages_sha256"][c] == h for c, h in before["messages_sha256"].items())
        console.print(
            f"human.mcap before / after, of {len(before['artifact_sha256'])} clips: same messages (every payload "
            f"byte) {same_messages}, byte-identical files {same_files}"
        )
    console.print(
        f"full LAFAN1 ({LAFAN1_TOTAL_FRAMES:,} frames) ingest units on 2 cores: "
        f"~{result['lafan1_full_ingest_s_on_2_cores']:.1f} s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=shared_dir() / "data" / "lafan1")
    parser.add_argument("--repeat", type=int, default=5, help="rounds per clip (each step's median is taken)")
    parser.add_argument("--before", metavar="REV", help="also run the toolkit steps of this git revision")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    parser.add_argument("--toolkit-only", action="store_true", help=argparse.SUPPRESS)  # the --before subprocess
    args = parser.parse_args()
    if args.toolkit_only:
        result = run(args.dir, args.repeat, with_peers=False)
    else:
        _clip_files(args.dir)
        before = run_revision(args.before, args.dir, args.repeat) if args.before else None
        result = run(args.dir, args.repeat)
        print_table(result, before)
        if before:
            result["before"] = {"revision": args.before, **before}
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
