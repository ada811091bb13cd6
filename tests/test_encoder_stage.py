"""The encoder stage's glue: units per variant, reads, run_unit, finalize, catalog split, errors.

Upstream entries are laid out as the store does (``<store>/<stage>/units/<key>/``) and hold real
``canonical.mcap`` / ``labels.mcap`` / ``catalog.json`` files written by the align and label
stages' writers, filled with the synthetic corpus.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

import crossbfm.stages.encoder as encoder_stage
from crossbfm.bfm.labels_io import write_latent_labels
from crossbfm.datasets.canonical import write_canonical
from crossbfm.datasets.human_mcap import frame_log_time_ns
from crossbfm.encoder.synthetic import synthetic_corpus
from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import StageContext, StageEntry, UnitRecord, unit_name
from crossbfm.stages.align import CANONICAL_FILE
from crossbfm.stages.encoder import EncoderParams, EncoderStage, read_split
from crossbfm.stages.label import LABELS_FILE

torch.set_num_threads(1)
CORPUS = synthetic_corpus(frames=200, train_clips=3, validation_clips=1)


def entry(tmp_path, stage, units):
    manifest = {"params": {}, "units": [{"name": u, "key": f"{stage}-{u}"} for u in units]}
    return StageEntry(stage, f"{stage}-key", tmp_path / stage / "entry", tmp_path, manifest)


def write_upstream(ctx):
    """The synthetic corpus as the ingest, align and label stages publish it."""
    ingest, align, label = (ctx.input(s) for s in ("ingest", "align", "label"))
    rows = [{"clip": c, "split": "train", "fps": 30.0} for c in CORPUS.train_clips]
    rows += [{"clip": c, "split": "validation", "fps": 30.0} for c in CORPUS.validation_clips]
    ingest.path.mkdir(parents=True)
    ingest.file("catalog.json").write_text(json.dumps(rows))
    for clip, z in CORPUS.labels.items():
        label.unit_dir(clip).mkdir(parents=True)
        write_latent_labels(label.unit_dir(clip) / LABELS_FILE, z, 30.0, {"clip": clip})
        for robot in CORPUS.robots:
            folder = align.unit_dir(unit_name(clip, robot))
            folder.mkdir(parents=True)
            times_ns = frame_log_time_ns(np.arange(len(z)), 30.0)
            write_canonical(folder / CANONICAL_FILE, CORPUS.features[robot][clip], times_ns, {"robot": robot})


def context(tmp_path, **params):
    clips = CORPUS.train_clips + CORPUS.validation_clips
    inputs = {
        "ingest": entry(tmp_path, "ingest", []),
        "align": entry(tmp_path, "align", [f"{c}__{r}" for c in clips for r in CORPUS.robots]),
        "label": entry(tmp_path, "label", list(clips)),
    }
    return StageContext(params=EncoderParams(**params), inputs=inputs, workspace=tmp_path / "ws")


def test_one_unit_per_variant_reading_only_its_robots(tmp_path):
    ctx = context(tmp_path, per_robot=True, leave_one_robot_out=True, data_fractions=(0.5,), widths=(64,))
    stage = EncoderStage()
    stage.validate(ctx)
    units = {u.name: u for u in stage.units(ctx)}
    assert list(units)[:4] == ["unified", "per_robot__robot_a", "per_robot__robot_b", "per_robot__robot_c"]
    assert {"loro__robot_a", "fraction__0.5", "width__64"} <= set(units)
    assert all(n.endswith("__robot_b") for n in units["per_robot__robot_b"].reads["align"])
    assert len(units["unified"].reads["align"]) == 4 * 3 and units["unified"].reads["label"] is None
    assert units["loro__robot_a"].fingerprint["train_robots"] == ["robot_b", "robot_c"]
    assert units["per_robot__robot_a"].fingerprint["model"]["hidden"] == 512  # the paper's width by default
    assert units["fraction__0.5"].fingerprint["fraction_budget"] == "steps"
    assert units["unified"].fingerprint["fraction_budget"] is None


def test_bad_parameters_are_refused_before_work(tmp_path):
    with pytest.raises(ConfigError, match="robot_z.*robot_a"):
        EncoderStage().validate(context(tmp_path, robots=("robot_z",)))
    with pytest.raises(ConfigError, match="multiple of heads"):
        EncoderStage().validate(context(tmp_path, hidden=100))
    with pytest.raises(ConfigError, match="max_len"):
        EncoderStage().validate(context(tmp_path, context_frames=2048))


def test_corpus_is_read_from_the_upstream_files(tmp_path):
    ctx = context(tmp_path)
    write_upstream(ctx)
    corpus, fps_hz = encoder_stage.load_corpus(ctx, ["robot_a", "robot_c"])
    assert fps_hz == 30.0 and corpus.robots == ("robot_a", "robot_c")
    assert corpus.train_clips == CORPUS.train_clips and corpus.validation_clips == CORPUS.validation_clips
    for clip in CORPUS.labels:
        np.testing.assert_array_equal(corpus.labels[clip], CORPUS.labels[clip])
        np.testing.assert_array_equal(corpus.features["robot_c"][clip], CORPUS.features["robot_c"][clip])
    (ctx.input("align").unit_dir(unit_name("clip01", "robot_c")) / CANONICAL_FILE).unlink()
    with pytest.raises(InputError, match="clip 'clip01' robot 'robot_c'.*canonical.mcap is missing"):
        encoder_stage.load_corpus(ctx, ["robot_c"])


def test_run_unit_and_finalize(tmp_path):
    robots = ("robot_a", "robot_b")
    ctx = context(
        tmp_path, hidden=32, heads=4, epochs=3, batch_windows=4, validate_every_epochs=2, device="cpu", threads=1, robots=robots,
        per_robot=True, per_robot_hidden=32, leave_one_robot_out=True, data_fractions=(0.5,),
    )  # fmt: skip
    write_upstream(ctx)
    stage = EncoderStage()
    records = {}
    for unit in stage.units(ctx):
        out = tmp_path / "out" / unit.name
        out.mkdir(parents=True)
        metrics = stage.run_unit(dataclasses.replace(ctx, scratch_dir=tmp_path / "scratch" / unit.name), unit, out)
        json.dumps(metrics, allow_nan=False)  # manifest-ready
        assert (out / "encoder.safetensors").is_file() and metrics["optimizer_steps"] > 0
        records[unit.name] = UnitRecord(unit.name, "k", metrics, (), 0.0, out)
    assert not any(p.is_file() for p in (tmp_path / "scratch").rglob("*"))  # checkpoints cleaned up
    assert records["fraction__0.5"].metrics["optimizer_steps"] == records["unified"].metrics["optimizer_steps"]
    assert records["fraction__0.5"].metrics["epochs"] > records["unified"].metrics["epochs"] == 3
    finals = [tmp_path / "final", tmp_path / "again"]
    for final in finals:
        final.mkdir()
        summary = stage.finalize(ctx, records, final)
    for name in ("variants.json", "variants.md"):  # computed from the stored units, reproducibly
        assert (finals[0] / name).read_bytes() == (finals[1] / name).read_bytes()
    assert set(summary["alignment"]) == set(robots) and len(summary["agreement_random"]) == 1
    assert set(summary["variants"]["unified"]) == set(encoder_stage.SUMMARY_KEYS)
    assert set(summary["per_robot_cross_agreement"]) == {"robot_a|robot_b"}
    assert summary["held_out"]["loro__robot_a"]["nearest_training_robot"] == "robot_b"
    text = (finals[0] / "variants.md").read_text()
    table = text.splitlines()
    assert table[2].startswith("| variant |") and table[4].startswith("| unified | robot_a,robot_b | 32 |")
    assert "| per_robot__robot_b | robot_b | yes |" in text and "| loro__robot_a | robot_a | no |" in text
    assert "## Per-robot encoders: cross-encoder agreement" in text and "| loro__robot_a | robot_a |" in text
    written = json.loads((finals[0] / "variants.json").read_text())
    assert written["variants"]["unified"]["hidden"] == 32
    held = written["held_out"]["loro__robot_a"]
    unified_a = records["unified"].metrics["alignment"]["robot_a"]
    assert held["held_out_alignment"] == records["loro__robot_a"].metrics["alignment"]["robot_a"]
    assert held["retained"] == pytest.approx(held["held_out_alignment"] / unified_a)
    cross = written["per_robot_cross_encoder"]
    assert cross["alignment"] == {
        r: pytest.approx(records[f"per_robot__{r}"].metrics["alignment"][r], rel=1e-9) for r in robots
    }
    records["per_robot__robot_a"] = dataclasses.replace(records["per_robot__robot_a"], folder=None)
    with pytest.raises(InputError, match="per_robot__robot_a.*encoder.safetensors not found"):
        stage.finalize(ctx, records, finals[0])


def test_variant_switches_are_unit_scoped_params():
    # choosing more variants must not change the unified unit (its key comes from its fingerprint)
    assert set(EncoderStage.unit_scoped_params) <= {f.name for f in dataclasses.fields(EncoderParams)}


def test_catalog_split(tmp_path):
    rows = [
        {"clip": "walk1_subject1", "split": "train", "fps": 30.0},
        {"clip": "walk2_subject1", "split": "validation", "fps": 30.0},
        {"clip": "dance1_subject2", "split": "train", "fps": 30.0},
    ]
    path = tmp_path / "catalog.json"
    path.write_text(json.dumps({"clips": rows}))
    assert read_split(path) == (("dance1_subject2", "walk1_subject1"), ("walk2_subject1",), 30.0)
    path.write_text(json.dumps(rows[:1] + [{"clip": "x1_subject1", "split": "test", "fps": 30.0}]))
    with pytest.raises(InputError, match=r"catalog.json: clips \['x1_subject1'\]"):
        read_split(path)
    with pytest.raises(InputError, match="cannot read the ingest catalog"):
        read_split(tmp_path / "missing.json")
