"""Ingest stage run directly (shared unit, units, finalize), catalog and splits, human-motion MCAP."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from crossbfm.datasets.bvh import load_bvh
from crossbfm.datasets.catalog import clips_in_split, parse_clip_name, read_catalog, split_clips
from crossbfm.datasets.human_mcap import read_clip_info, read_human_motion
from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import StageContext, UnitRecord
from crossbfm.stages.ingest import CATALOG_FILE, MOTION_FILE, IngestParams, IngestStage

WALK4_HUMAN_MCAP_SHA256 = "bf991fe045eb494f8a88a7424912c84e65133a80cbd7cddcb21c1b5591b4fc67"
"""The whole file, lz4 chunks (zstd level 3 before issue 18 row 1: 3caac0ef...)."""
WALK4_MESSAGES_SHA256 = "1d2c6428ac9e369f8c6ee30976e3e872978002cada233f375a009c5e463b26dc"
"""Every message's payload in order: unchanged by the change of compression."""


def _run_stage(params: IngestParams, workspace: Path) -> tuple[StageContext, dict[str, UnitRecord], Path, dict]:
    """What the engine does, in-process: validate, shared unit, every unit, finalize."""
    stage = IngestStage()
    ctx = StageContext(params=params, inputs={}, workspace=workspace)
    stage.validate(ctx)
    shared = stage.shared_unit(ctx)
    if shared is not None:
        shared_dir = workspace / "shared"
        shared_dir.mkdir(parents=True)
        stage.run_unit(ctx, shared, shared_dir)
        ctx = StageContext(params=params, inputs={}, workspace=workspace, shared_dir=shared_dir)
    records = {}
    for unit in stage.units(ctx):
        out = workspace / "units" / unit.name
        out.mkdir(parents=True)
        records[unit.name] = UnitRecord(unit.name, "key", stage.run_unit(ctx, unit, out), (), 0.0)
    final = workspace / "final"
    final.mkdir(parents=True)
    metrics = stage.finalize(ctx, records, final)
    return ctx, records, final, metrics


def test_synthetic_source_end_to_end(tmp_path: Path):
    params = IngestParams(
        duration_s=9 * 2 * 4.0, clips_per_behaviour=2, split_quota="walk:1,*:0", clips=("walk*", "jump*", "idle1*")
    )
    ctx, records, final, metrics = _run_stage(params, tmp_path)
    assert sorted(records) == ["idle1_subject1", "jump1_subject1", "jump2_subject2", "walk1_subject1", "walk2_subject2"]
    assert metrics["clips"] == 5 and metrics["frames"] == 5 * 120 and metrics["validation_clips"] == 1
    catalog = read_catalog(final / CATALOG_FILE)
    assert [e.split for c, e in catalog.items() if c.startswith("walk")].count("validation") == 1
    assert clips_in_split(final / CATALOG_FILE, "validation")[0].startswith("walk")
    entry = catalog["jump2_subject2"]
    assert (entry.info.behaviour, entry.info.take, entry.info.subject, entry.info.fps) == ("jump", 2, 2, 30.0)
    # the unit's MCAP holds exactly what the reader makes of the shared unit's BVH file
    bvh_path = ctx.shared_dir / "jump2_subject2.bvh"
    motion = read_human_motion(tmp_path / "units" / "jump2_subject2" / MOTION_FILE)
    expected = load_bvh(bvh_path)
    assert np.array_equal(motion.joint_pos_w, expected.joint_pos_w)
    assert np.array_equal(motion.joint_quat_w, expected.joint_quat_w)
    assert motion.skeleton == expected.skeleton and motion.clip == "jump2_subject2"
    import hashlib

    assert entry.info.source_sha256 == hashlib.sha256(bvh_path.read_bytes()).hexdigest()


def test_units_are_byte_deterministic(tmp_path: Path):
    params = IngestParams(duration_s=9 * 2.0, clips_per_behaviour=1, clips=("dance*",))
    _run_stage(params, tmp_path / "a")
    _run_stage(params, tmp_path / "b")
    for sub in ("units/dance1_subject1/human.mcap", "shared/dance1_subject1.bvh", "final/catalog.json"):
        assert (tmp_path / "a" / sub).read_bytes() == (tmp_path / "b" / sub).read_bytes(), sub


def test_lafan_source_real_clip_and_time_range(tmp_path: Path, lafan_dir: Path):
    params = IngestParams(source="lafan", lafan_dir=str(lafan_dir), clips=("walk*", "push1_*"))
    stage = IngestStage()
    ctx = StageContext(params=params, inputs={}, workspace=tmp_path)
    stage.validate(ctx)
    assert stage.shared_unit(ctx) is None
    units = stage.units(ctx)
    assert [u.name for u in units] == ["push1_subject2", "walk4_subject1"]
    assert len(units[1].fingerprint["sha256"]) == 64
    metrics = stage.run_unit(ctx, units[1], tmp_path)
    assert metrics["info"]["num_frames"] == 4918 and metrics["info"]["behaviour"] == "walk"
    path = tmp_path / MOTION_FILE
    info = read_clip_info(path)
    assert info.source_file == "walk4_subject1.bvh" and info.subject == 1
    whole = read_human_motion(path)
    window = read_human_motion(path, start_s=10.0, end_s=12.0)
    assert window.start_frame == 300 and window.num_frames == 60
    assert np.array_equal(window.joint_pos_w, whole.joint_pos_w[300:360])
    assert np.allclose(window.timestamps_s, np.arange(300, 360) / 30.0)
    with pytest.raises(InputError, match="no frames"):
        read_human_motion(path, start_s=1000.0, end_s=1001.0)
    # the messages as the toolkit wrote them before the issue-18 parser and FK (np.loadtxt, stacked
    # quaternions): those changes kept every bit (numpy 2.3 on x86-64); the file as lz4 chunks hold them
    with open(path, "rb") as f:
        payloads = b"".join(message.data for _, _, message in make_reader(f).iter_messages())
    assert hashlib.sha256(payloads).hexdigest() == WALK4_MESSAGES_SHA256
    assert hashlib.sha256(path.read_bytes()).hexdigest() == WALK4_HUMAN_MCAP_SHA256
    with open(path, "rb") as f:
        assert {chunk.compression for chunk in make_reader(f).get_summary().chunk_indexes} == {"lz4"}


def _bad_folder(tmp_path: Path, lafan_dir: Path) -> Path:
    folder = tmp_path / "lafan"
    folder.mkdir()
    raw = (lafan_dir / "push1_subject2.bvh").read_bytes()
    (folder / "push1_subject2.bvh").write_bytes(raw)
    (folder / "walk1_subject9.bvh").write_bytes(raw[: len(raw) // 2])  # truncated
    (folder / "notes.bvh").write_bytes(b"hello")
    return folder


def test_bad_files_fail_the_unit_or_are_skipped(tmp_path: Path, lafan_dir: Path):
    folder = _bad_folder(tmp_path, lafan_dir)
    stage = IngestStage()
    ctx = StageContext(params=IngestParams(source="lafan", lafan_dir=str(folder)), inputs={}, workspace=tmp_path)
    units = {u.name: u for u in stage.units(ctx)}
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(InputError, match=r"walk1_subject9\.bvh:\d+: .*(values|truncated)"):
        stage.run_unit(ctx, units["walk1_subject9"], out)
    _, records, final, metrics = _run_stage(
        IngestParams(source="lafan", lafan_dir=str(folder), on_error="skip"), tmp_path / "ws"
    )
    assert metrics["clips"] == 1
    skipped = {s["clip"]: s for s in metrics["skipped"]}
    assert sorted(skipped) == ["notes", "walk1_subject9"]
    assert "not a BVH file" in skipped["notes"]["error"] and skipped["notes"]["file"] == "notes.bvh"
    assert json.loads((final / CATALOG_FILE).read_text())["skipped"] == metrics["skipped"]
    assert list(read_catalog(final / CATALOG_FILE)) == ["push1_subject2"]


def test_validation_errors(tmp_path: Path, lafan_dir: Path):
    stage = IngestStage()

    def check(params, error, pattern):
        with pytest.raises(error, match=pattern):
            stage.validate(StageContext(params=params, inputs={}, workspace=tmp_path))

    check(IngestParams(source="lafan", lafan_dir=str(tmp_path / "nope")), ConfigError, "is not a folder")
    check(IngestParams(split_quota="walk=3"), ConfigError, "split quota item 'walk=3'")
    check(IngestParams(clips=("nothing*",)), ConfigError, "no clip matches")
    check(IngestParams(duration_s=0.0), ConfigError, "duration_s must be > 0")
    folder = tmp_path / "dup"
    (folder / "a").mkdir(parents=True)
    (folder / "b").mkdir()
    for sub in ("a", "b"):
        (folder / sub / "walk1_subject1.bvh").write_bytes((lafan_dir / "push1_subject2.bvh").read_bytes())
    check(
        IngestParams(source="lafan", lafan_dir=str(folder)),
        InputError,
        "duplicate clip name 'walk1_subject1': a/walk1_subject1.bvh and b/",
    )


def test_clip_names_and_split_quotas():
    assert parse_clip_name("dance1_subject2") == parse_clip_name("dance1_subject2")
    name = parse_clip_name("fallAndGetUp3_subject1")
    assert (name.behaviour, name.take, name.subject) == ("fallAndGetUp", 3, 1)
    with pytest.raises(InputError, match="notes"):
        parse_clip_name("notes")
    clips = [f"walk{k}_subject{k}" for k in range(1, 7)] + ["run1_subject1", "run2_subject2", "jump1_subject1"]
    split = split_clips(clips, "walk:3,*:1", seed=0)
    assert sorted(split) == sorted(clips)
    assert sum(split[c] == "validation" for c in clips[:6]) == 3
    assert sum(split[c] == "validation" for c in ("run1_subject1", "run2_subject2")) == 1
    assert split["jump1_subject1"] == "train"  # a behaviour keeps at least one training clip
    assert split == split_clips(list(reversed(clips)), "walk:3,*:1", seed=0)  # order-independent
    seeds = {
        tuple(sorted(c for c, s in split_clips(clips, "walk:3", seed=k).items() if s == "validation")) for k in range(8)
    }
    assert len(seeds) > 2  # the seed matters
    without_runs = split_clips(clips[:6], "walk:3,*:1", seed=0)
    assert all(without_runs[c] == split[c] for c in clips[:6])  # filtering one behaviour keeps the others


def test_through_the_engine_cached_and_failing(tmp_path: Path, lafan_dir: Path):
    import crossbfm.pipeline as pipeline
    from crossbfm.errors import StageFailedError

    overrides = {"ingest.duration_s": 18.0, "ingest.clips_per_behaviour": 1}
    first = pipeline.run(until="ingest", workspace=tmp_path / "ws", overrides=overrides)
    assert first.stages["ingest"]["status"] == "built"
    assert first.stages["ingest"]["metrics"]["clips"] == 9
    again = pipeline.run(until="ingest", workspace=tmp_path / "ws", overrides=overrides)
    assert again.stages["ingest"]["status"] == "cached"
    bad = _bad_folder(tmp_path, lafan_dir)
    with pytest.raises(
        StageFailedError, match=r"(?s)2 of 3 units failed.*notes\.bvh:1: not a BVH.*walk1_subject9\.bvh:\d+"
    ):
        pipeline.run(
            until="ingest",
            workspace=tmp_path / "ws2",
            overrides={"ingest.source": "lafan", "ingest.lafan_dir": str(bad)},
        )


def test_read_ingested_clip_from_the_store(tmp_path: Path):
    import crossbfm.pipeline as pipeline
    from crossbfm.datasets.human_mcap import read_ingested_clip
    from crossbfm.pipeline.api import open_pipeline

    overrides = {"ingest.duration_s": 18.0, "ingest.clips_per_behaviour": 1, "ingest.clips": ["walk*", "run*"]}
    pipeline.run(until="ingest", workspace=tmp_path, overrides=overrides)
    entry = open_pipeline(tmp_path, overrides=overrides).entry("ingest")
    window = read_ingested_clip(entry, "run1_subject1", start_s=0.5, end_s=1.0)
    assert (window.clip, window.start_frame, window.num_frames) == ("run1_subject1", 15, 15)
    with pytest.raises(InputError, match="clip 'idle1_subject1' is not in the ingest entry"):
        read_ingested_clip(entry, "idle1_subject1")


def test_split_and_filter_changes_rerun_only_what_they_touch(tmp_path: Path):
    import crossbfm.pipeline as pipeline

    base = {"ingest.duration_s": 18.0, "ingest.clips_per_behaviour": 2, "ingest.clips": ["walk*"]}
    built = pipeline.run(until="ingest", workspace=tmp_path, overrides=base).stages["ingest"]
    assert built["units_built"] == 3  # shared corpus + 2 clips
    resplit = pipeline.run(until="ingest", workspace=tmp_path, overrides={**base, "ingest.split_quota": "walk:1"})
    assert resplit.stages["ingest"]["status"] == "built"
    assert (resplit.stages["ingest"]["units_built"], resplit.stages["ingest"]["units_reused"]) == (0, 3)
    assert resplit.stages["ingest"]["metrics"]["validation_clips"] == 1
    wider = pipeline.run(until="ingest", workspace=tmp_path, overrides={**base, "ingest.clips": ["walk*", "run1*"]})
    assert (wider.stages["ingest"]["units_built"], wider.stages["ingest"]["units_reused"]) == (1, 3)
    reseeded = pipeline.run(until="ingest", workspace=tmp_path, overrides={**base, "ingest.seed": 1})
    assert reseeded.stages["ingest"]["units_built"] == 3  # a new corpus


def _corpus_with_unusable_clips(folder: Path) -> dict[str, str]:
    """Four LAFAN-layout BVH files from the synthetic corpus: one good, three the retargeter cannot
    use. Returns ``{clip: reason the error must give}``."""
    import dataclasses

    from crossbfm.datasets.bvh import format_bvh, parse_bvh
    from crossbfm.datasets.synthetic import SyntheticCorpusConfig, write_corpus

    config = SyntheticCorpusConfig(duration_s=9 * 2.0, clips_per_behaviour=1)
    paths = {p.stem: p for p in write_corpus(config, folder)}
    for clip in set(paths) - {"walk1_subject1", "run1_subject1", "jump1_subject1", "idle1_subject1"}:
        paths[clip].unlink()
    raw = paths["run1_subject1"].read_bytes()
    paths["run1_subject1"].write_bytes(raw.replace(b"ROOT Hips", "ROOT Hïps".encode()))  # non-ASCII root name
    raw = paths["jump1_subject1"].read_bytes()
    paths["jump1_subject1"].write_bytes(raw.replace(b"JOINT LeftToe", b"JOINT L\xfe\xffToe"))  # garbled bytes
    bvh = parse_bvh(paths["idle1_subject1"].read_bytes(), source="idle")
    paths["idle1_subject1"].write_bytes(format_bvh(dataclasses.replace(bvh, values=bvh.values[:1]), newline="\r\n"))
    return {
        "run1_subject1": "lacks 1 of the LAFAN1 joints the retargeter needs: ['Hips']",
        "jump1_subject1": "lacks 1 of the LAFAN1 joints the retargeter needs: ['LeftToe']",
        "idle1_subject1": "1 frame(s); the retargeter needs at least 2",
    }


def test_clips_the_retargeter_cannot_use_fail_or_are_skipped_at_ingest(tmp_path: Path):
    """Through real `pipeline` processes: each bad clip named with its file and reason; the good clip kept
    and, since ``on_error`` only decides what a bad clip does, never re-run when it changes."""
    import subprocess
    import sys

    folder = tmp_path / "lafan"
    reasons = _corpus_with_unusable_clips(folder)
    workspace = tmp_path / "ws"

    def ingest(on_error: str) -> subprocess.CompletedProcess:
        sets = ["ingest.source=lafan", f"ingest.lafan_dir={folder}", f"ingest.on_error={on_error}"]
        cmd = [
            sys.executable,
            "-m",
            "crossbfm.pipeline.cli",
            "run",
            "--until",
            "ingest",
            "-j",
            "1",
            "-w",
            str(workspace),
        ]
        return subprocess.run(
            [*cmd, *(a for s in sets for a in ("--set", s))], capture_output=True, text=True, timeout=120
        )

    failed = ingest("fail")
    assert failed.returncode == 1, failed.stderr
    assert "3 of 4 units failed" in failed.stderr and "Traceback" not in failed.stderr
    for clip, reason in reasons.items():
        line = next(line for line in failed.stderr.splitlines() if f"[clip={clip}]" in line)
        assert f"{folder / clip}.bvh" in line and reason in line, line
    assert len(list((workspace / "store" / "ingest" / "units").glob("*/human.mcap"))) == 1  # the good clip is kept

    skipped = ingest("skip")
    assert skipped.returncode == 0, skipped.stderr
    assert "units 3 built / 1 reused" in skipped.stderr  # the good clip is not re-run
    entry = next((workspace / "store" / "ingest").glob("*/catalog.json"))
    catalog = json.loads(entry.read_text())
    assert [row["clip"] for row in catalog["clips"]] == ["walk1_subject1"]
    assert {s["clip"]: s["file"] for s in catalog["skipped"]} == {clip: f"{clip}.bvh" for clip in reasons}
    for row in catalog["skipped"]:
        assert reasons[row["clip"]] in row["error"] and str(folder) in row["error"]

    again = ingest("fail")  # the skipped records are reused, and refused again
    assert again.returncode == 1 and "3 of 4 clips cannot be used" in again.stderr, again.stderr
    assert all(f"[clip={clip}]" in again.stderr for clip in reasons)


def test_too_short_or_foreign_skeleton_through_the_stage(tmp_path: Path):
    folder = tmp_path / "lafan"
    reasons = _corpus_with_unusable_clips(folder)
    stage = IngestStage()
    ctx = StageContext(params=IngestParams(source="lafan", lafan_dir=str(folder)), inputs={}, workspace=tmp_path)
    units = {u.name: u for u in stage.units(ctx)}
    for clip, reason in reasons.items():
        out = tmp_path / clip
        out.mkdir()
        with pytest.raises(InputError, match=re.escape(f"{folder / clip}.bvh: ") + ".*" + re.escape(reason)):
            stage.run_unit(ctx, units[clip], out)
