"""The label stage: shared source unit (fb-offline training or a bfm-zero checkpoint), labels per clip.

Upstream entries are laid out as the store does (``<store>/<stage>/units/<key>/``) and hold real
``catalog.json`` / ``motion.mcap`` files written with the ingest catalog format and the retarget
stage's writer, filled with synthetic G1 motion.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_fb import synthetic_g1_motion, write_bfm_zero_release

from crossbfm.bfm.g1_obs import G1_JOINT_NAMES
from crossbfm.bfm.labels_io import read_labels_metadata, read_latent_labels, write_latent_labels
from crossbfm.bfm.sources import load_source
from crossbfm.datasets.catalog import ClipInfo
from crossbfm.datasets.robot_motion import RobotMotion, write_robot_motion
from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import StageContext, StageEntry, unit_name
from crossbfm.stages.label import LABELS_FILE, SOURCE_UNIT, LabelParams, LabelStage

torch.set_num_threads(1)

CLIPS = {
    "march1_subject1": ("march", "train"),
    "wave1_subject1": ("wave", "train"),
    "march2_subject2": ("march", "validation"),
}
TINY = {"fb_steps": 20, "fb_batch_size": 64}


def entry(tmp_path, stage, units):
    manifest = {"params": {}, "units": [{"name": u, "key": f"{stage}-{u}"} for u in units]}
    return StageEntry(stage, f"{stage}-key", tmp_path / stage / "entry", tmp_path, manifest)


def g1_motion(clip: str, kind: str, joint_names=G1_JOINT_NAMES) -> RobotMotion:
    qpos, qvel, fps = synthetic_g1_motion(kind, seconds=3.0 if kind == "march" else 2.0)
    return RobotMotion(
        clip=clip,
        robot="g1",
        fps=fps,
        joint_names=tuple(joint_names),
        key_present=np.ones(8, dtype=bool),
        qpos=qpos,
        qvel=qvel,
        key_body_pos_w=np.zeros((len(qpos), 8, 3)),
    )


def context(tmp_path, motions=None, **params) -> StageContext:
    """Ingest catalog + retarget G1 motions under ``tmp_path`` and a label context reading them."""
    ingest = entry(tmp_path, "ingest", list(CLIPS))
    retarget = entry(tmp_path, "retarget", [unit_name(c, r) for c in CLIPS for r in ("g1", "t1")])
    if not ingest.path.exists():
        rows = []
        for clip, (kind, split) in CLIPS.items():
            motion = (motions or {}).get(clip) or g1_motion(clip, kind)
            info = ClipInfo(
                clip,
                kind,
                1,
                1,
                30.0,
                motion.num_frames,
                motion.num_frames / 30.0,
                "synthetic",
                f"{clip}.bvh",
                "0" * 64,
            )
            rows.append({**info.to_json(), "split": split})
            folder = retarget.unit_dir(unit_name(clip, "g1"))
            folder.mkdir(parents=True)
            write_robot_motion(folder / "motion.mcap", motion)
        ingest.path.mkdir(parents=True)
        ingest.file("catalog.json").write_text(json.dumps({"clips": rows}))
    return StageContext(
        params=LabelParams(**params), inputs={"ingest": ingest, "retarget": retarget}, workspace=tmp_path / "ws"
    )


def run_stage(ctx: StageContext, out_root) -> StageContext:
    """What the engine does: validate, shared unit first, then every clip unit, then finalize."""
    stage = LabelStage()
    stage.validate(ctx)
    shared = stage.shared_unit(ctx)
    shared_dir = out_root / "shared"
    shared_dir.mkdir(parents=True)
    stage.run_unit(ctx, shared, shared_dir)
    ctx = StageContext(params=ctx.params, inputs=ctx.inputs, workspace=ctx.workspace, shared_dir=shared_dir)
    for unit in stage.units(ctx):
        (out_root / unit.name).mkdir()
        stage.run_unit(ctx, unit, out_root / unit.name)
    return ctx


def test_stage_reads_ingest_and_retarget():
    assert LabelStage.inputs == ("ingest", "retarget")
    assert LabelParams().source == "fb-offline" and LabelParams().root_angular_velocity_frame == "world"


def test_fb_offline_trains_on_training_clips_and_labels_every_clip(tmp_path):
    ctx = context(tmp_path, **TINY)
    stage = LabelStage()
    shared = stage.shared_unit(ctx)
    assert shared.name == SOURCE_UNIT
    assert shared.reads == {"retarget": ("march1_subject1__g1", "wave1_subject1__g1")}  # no validation clip
    units = stage.units(ctx)
    assert [u.name for u in units] == list(CLIPS)
    assert units[0].reads == {"retarget": ("march1_subject1__g1",)}
    assert units[0].labels == {"clip": "march1_subject1", "robot": "g1"}

    ctx = run_stage(ctx, tmp_path / "out")
    training = json.loads((ctx.shared_dir / "training.json").read_text())
    assert training["clips"] == ["march1_subject1", "wave1_subject1"] and training["steps"] == 20
    source = load_source("fb-offline", ctx.shared_dir)
    for clip, (kind, _) in CLIPS.items():
        labels = read_latent_labels(tmp_path / "out" / clip / LABELS_FILE)
        motion = g1_motion(clip, kind)
        assert labels.shape == (motion.num_frames, 256) and labels.dtype == np.float32  # 30 fps timeline
        np.testing.assert_allclose(np.linalg.norm(labels, axis=1), 16.0, rtol=1e-5)
        np.testing.assert_array_equal(labels, source.motion_latents(motion.qpos, motion.qvel))
        assert read_labels_metadata(tmp_path / "out" / clip / LABELS_FILE)["clip"] == clip
    summary = stage.finalize(ctx, {}, tmp_path / "out")
    assert summary["source"] == "fb-offline" and summary["training"]["transitions"] > 0


def test_rerun_is_byte_identical(tmp_path):
    outputs = []
    for run in ("a", "b"):
        ctx = run_stage(context(tmp_path / run, **TINY), tmp_path / run / "out")
        outputs.append(
            [(ctx.shared_dir / "model.safetensors").read_bytes()]
            + [(tmp_path / run / "out" / c / LABELS_FILE).read_bytes() for c in CLIPS]
        )
    assert outputs[0] == outputs[1]


def test_bfm_zero_source_uses_the_checkpoint(tmp_path):
    release = tmp_path / "release"
    write_bfm_zero_release(release, seed=5)
    ctx = context(tmp_path, source="bfm-zero", checkpoint=str(release))
    shared = LabelStage().shared_unit(ctx)
    assert shared.reads == {} and len(shared.fingerprint["checkpoint_sha256"]) == 64
    run_stage(ctx, tmp_path / "out")
    motion = g1_motion("wave1_subject1", "wave")
    expected = load_source("bfm-zero", release).motion_latents(motion.qpos, motion.qvel)
    np.testing.assert_array_equal(read_latent_labels(tmp_path / "out" / "wave1_subject1" / LABELS_FILE), expected)


def test_bad_inputs_are_reported_with_clip_and_robot(tmp_path):
    with pytest.raises(ConfigError, match="fb_steps >= 1"):
        LabelStage().validate(context(tmp_path / "a", fb_steps=0))
    with pytest.raises(ConfigError, match="needs label.checkpoint"):
        LabelStage().validate(context(tmp_path / "a", source="bfm-zero"))
    with pytest.raises(InputError, match="no BFM checkpoint"):
        LabelStage().validate(context(tmp_path / "a", source="bfm-zero", checkpoint=str(tmp_path / "nowhere")))
    ctx = context(tmp_path / "a")
    partial = entry(tmp_path / "a", "retarget", ["march1_subject1__g1"])
    with pytest.raises(InputError, match="wave1_subject1"):
        LabelStage().validate(
            StageContext(params=ctx.params, inputs={**ctx.inputs, "retarget": partial}, workspace=ctx.workspace)
        )
    renamed = list(G1_JOINT_NAMES)
    renamed[3] = "knee"
    bad = {"wave1_subject1": g1_motion("wave1_subject1", "wave", joint_names=renamed)}
    ctx = context(tmp_path / "b", motions=bad, **TINY)
    stage = LabelStage()
    unit = next(u for u in stage.units(ctx) if u.name == "wave1_subject1")
    with pytest.raises(InputError, match=r"clip 'wave1_subject1' robot g1: joints"):
        stage.run_unit(ctx, unit, tmp_path / "b" / "out")


def test_labels_file_round_trip_and_corruption(tmp_path):
    z = np.random.default_rng(0).normal(size=(12, 256)).astype(np.float32)
    write_latent_labels(tmp_path / "labels.mcap", z, 30.0, {"clip": "walk1_subject1"}, start_frame=5)
    np.testing.assert_array_equal(read_latent_labels(tmp_path / "labels.mcap"), z)
    data = (tmp_path / "labels.mcap").read_bytes()
    (tmp_path / "broken.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="broken.mcap"):
        read_latent_labels(tmp_path / "broken.mcap")


@pytest.mark.slow
def test_pipeline_runs_label_and_caches_it(tmp_path):
    """The real engine: synthetic corpus -> G1 retarget -> label; rerun reuses, a changed seed retrains."""
    from crossbfm.pipeline import run

    overrides = {"ingest.duration_s": 30.0, "retarget.robots": ["g1"], "label.fb_steps": 20}
    first = run(until="label", workspace=tmp_path, jobs=1, overrides=overrides).stages["label"]
    assert first["status"] == "built" and first["metrics"]["frames"] > 0
    again = run(until="label", workspace=tmp_path, jobs=1, overrides=overrides).stages["label"]
    assert again["status"] != "built" and again["key"] == first["key"]
    reseeded = run(until="label", workspace=tmp_path, jobs=1, overrides={**overrides, "label.seed": 1})
    assert reseeded.stages["label"]["key"] != first["key"]
    assert (
        reseeded.stages["retarget"]["key"]
        == run(until="retarget", workspace=tmp_path, overrides=overrides).stages["retarget"]["key"]
    )
