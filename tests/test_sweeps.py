"""The retarget-corruption sweep (issue 8): corruptions, the phase scan of a trained encoder, and the stage.

The corpus is built in the canonical layout (joint slots with a presence mask and consistent slot
velocities, labels a nonlinear function of the same hidden motion), so the joint corruptions hit
exactly what the encoder reads. The stage tests run the real engine on a graph of small upstream
stages that write that corpus with the real writers (``catalog.json``, ``canonical.mcap``,
``labels.mcap``), the real encoder stage and the sweep stage.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from crossbfm.align.phase import mean_cosine, phase_scan_clips
from crossbfm.datasets.canonical import CANONICAL_DIM, JOINT_MASK, JOINT_POS, JOINT_VEL, NUM_SLOTS, write_canonical
from crossbfm.encoder.dataset import EncoderCorpus
from crossbfm.encoder.model import EncoderConfig
from crossbfm.encoder.train import TrainConfig, train_encoder
from crossbfm.errors import ConfigError
from crossbfm.pipeline.registry import StageGraph
from crossbfm.pipeline.stage import Stage, UnitSpec, unit_name
from crossbfm.stages.encoder import EncoderStage
from crossbfm.stages.sweep import SweepParams, SweepStage, grid_points
from crossbfm.sweeps.cli import grid_overrides
from crossbfm.sweeps.corruptions import (
    Corruption,
    clip_offset_frames,
    corrupt_clip,
    joint_bias_vector,
    joint_present_mask,
)
from crossbfm.sweeps.evaluate import deploy_point, injected_offsets
from crossbfm.sweeps.report import COLUMNS, TRACKING_COLUMNS, sweep_rows, write_plot

torch.set_num_threads(1)
FPS_HZ = 30.0


def layout_corpus(robots=("robot_a", "robot_b"), *, clips=6, validation=2, frames=240, state_dim=6, seed=0):
    """Hidden motion s_t (sinusoids); z*_t = 16 normalize(tanh(A s_t)); robot joints 0.6 tanh(W_r s_t) on its slots."""
    rng = np.random.default_rng(seed)
    label_map = rng.normal(size=(state_dim, 256)) / np.sqrt(state_dim)
    names = [f"clip{i:02d}" for i in range(clips)]
    states = {}
    for name in names:
        time_s = np.arange(int(frames * rng.uniform(0.8, 1.0)))[:, None] / FPS_HZ
        frequency_hz = rng.uniform(0.3, 1.5, (1, state_dim))
        states[name] = np.sin(2 * np.pi * frequency_hz * time_s + rng.uniform(0, 2 * np.pi, (1, state_dim)))
    labels = {}
    for name, s in states.items():
        y = np.tanh(s @ label_map)
        labels[name] = (16 * y / np.linalg.norm(y, axis=1, keepdims=True)).astype(np.float32)
    features = {}
    for robot in robots:
        present = np.zeros(NUM_SLOTS)
        present[rng.choice(NUM_SLOTS, 24, replace=False)] = 1.0
        mix = rng.normal(size=(state_dim, NUM_SLOTS))
        features[robot] = {}
        for name, s in states.items():
            x = np.zeros((len(s), CANONICAL_DIM))
            angles = 0.6 * np.tanh(s @ mix) * present
            x[:, JOINT_POS], x[:, JOINT_VEL], x[:, JOINT_MASK] = angles, np.gradient(angles, axis=0) * FPS_HZ, present
            features[robot][name] = x.astype(np.float32)
    return EncoderCorpus(features, labels, tuple(names[: clips - validation]), tuple(names[clips - validation :]))


CORPUS = layout_corpus()
TINY_ENCODER = {
    "encoder.hidden": 32,
    "encoder.heads": 4,
    "encoder.layers": 2,
    "encoder.epochs": 30,
    "encoder.batch_windows": 8,
    "encoder.learning_rate": 2e-3,
    "encoder.validate_every_epochs": 30,
    "encoder.device": "cpu",
}


@pytest.fixture(scope="module")
def trained():
    """A small encoder trained on CORPUS (a few seconds), with its context length."""
    import tempfile
    from pathlib import Path

    config = TrainConfig(epochs=30, batch_windows=8, learning_rate=2e-3, validate_every_epochs=30, device="cpu")
    with tempfile.TemporaryDirectory() as scratch:
        result = train_encoder(
            CORPUS, EncoderConfig(hidden=32, heads=4, layers=2), config, Path(scratch),
            train_robots=CORPUS.robots, eval_robots=CORPUS.robots,
        )  # fmt: skip
    return result.model, config.context_frames


def deploy(model_and_context, corruption, robot="robot_a", max_offset=10):
    model, context = model_and_context
    return deploy_point(
        model, CORPUS, robot, corruption, context_frames=context, max_phase_offset=max_offset,
        seed=0, fps_hz=FPS_HZ, bias_rms_rad=0.027,
    )  # fmt: skip


# ----------------------------------------------------------------------------------- corruptions
def test_bias_vector_is_one_fixed_offset_of_the_stated_rms_on_present_slots():
    frames = CORPUS.features["robot_a"]["clip00"]
    present = joint_present_mask(frames)
    bias = joint_bias_vector(present, 0.027, seed=0)
    assert np.sqrt(np.mean(bias[present > 0] ** 2)) == pytest.approx(0.027, rel=1e-12)
    assert np.all(bias[present == 0] == 0)
    assert np.array_equal(bias, joint_bias_vector(present, 0.027, seed=0))
    assert not np.allclose(bias, joint_bias_vector(present, 0.027, seed=1))
    for clip in ("clip00", "clip03"):  # the same offset on every frame of every clip
        clean = CORPUS.features["robot_a"][clip]
        x2 = corrupt_clip(clean, Corruption("bias", 2.0), clip=clip, seed=0, fps_hz=FPS_HZ, bias_rad=bias)
        np.testing.assert_allclose(
            x2[:, JOINT_POS] - clean[:, JOINT_POS], np.broadcast_to(2 * bias, (len(clean), 33)), atol=1e-6
        )
        np.testing.assert_allclose(x2[:, JOINT_VEL], clean[:, JOINT_VEL], atol=1e-4)  # a constant has no velocity
        assert np.array_equal(np.delete(x2, np.r_[64:130], axis=1), np.delete(clean, np.r_[64:130], axis=1))


def test_bias_x0_equals_clean_bit_for_bit(trained):
    clean = CORPUS.features["robot_a"]["clip04"]
    bias = joint_bias_vector(joint_present_mask(clean), 0.027, seed=0)
    for zero in (Corruption("bias", 0.0), Corruption("noise", 0.0), Corruption("shift", 0)):
        corrupted = corrupt_clip(clean, zero, clip="clip04", seed=0, fps_hz=FPS_HZ, bias_rad=bias)
        assert corrupted.dtype == np.float32 and np.array_equal(corrupted, clean), zero
    assert deploy(trained, Corruption("bias", 0.0)) == deploy(trained, Corruption("clean"))
    assert deploy(trained, Corruption("bias", 8.0))["alignment"] < deploy(trained, Corruption("clean"))["alignment"]


def test_noise_is_per_frame_and_joint_on_present_slots_with_consistent_velocities():
    clean = CORPUS.features["robot_b"]["clip01"]
    noisy = corrupt_clip(clean, Corruption("noise", 0.05), clip="clip01", seed=3, fps_hz=FPS_HZ)
    delta = (noisy[:, JOINT_POS] - clean[:, JOINT_POS]).astype(np.float64)
    present = joint_present_mask(clean) > 0
    assert np.all(delta[:, ~present] == 0)
    assert np.std(delta[:, present]) == pytest.approx(0.05, rel=0.05)
    assert abs(np.corrcoef(delta[:-1, present].ravel(), delta[1:, present].ravel())[0, 1]) < 0.05  # white in time
    recomputed = np.gradient(noisy[:, JOINT_POS].astype(np.float64), axis=0) * FPS_HZ
    np.testing.assert_allclose(noisy[:, JOINT_VEL], recomputed, atol=2e-4)
    again = corrupt_clip(clean, Corruption("noise", 0.1), clip="clip01", seed=3, fps_hz=FPS_HZ)
    np.testing.assert_allclose(again[:, JOINT_POS] - clean[:, JOINT_POS], 2 * delta, atol=1e-5)  # one draw, scaled
    other = corrupt_clip(
        CORPUS.features["robot_b"]["clip02"], Corruption("noise", 0.05), clip="clip02", seed=3, fps_hz=FPS_HZ
    )
    assert not np.allclose(other[:50, JOINT_POS] - CORPUS.features["robot_b"]["clip02"][:50, JOINT_POS], delta[:50])


def test_per_clip_offsets_are_drawn_independently_per_clip():
    clips = [f"walk{i}_subject{i % 5}" for i in range(600)]
    k = 3
    offsets = np.array([clip_offset_frames(0, c, k) for c in clips])
    # one clip's draw depends on (seed, clip) only: not on the order or the other clips
    assert [clip_offset_frames(0, c, k) for c in reversed(clips[:50])] == list(offsets[:50][::-1])
    counts = np.bincount(offsets + k, minlength=2 * k + 1)
    assert offsets.min() == -k and offsets.max() == k
    assert np.all(np.abs(counts - 600 / 7) < 4 * np.sqrt(600 / 7))  # uniform over {-k..k}
    assert abs(np.corrcoef(offsets[:-1], offsets[1:])[0, 1]) < 0.15  # neighbouring clips unrelated
    assert (
        np.mean([clip_offset_frames(1, c, k) == o for c, o in zip(clips, offsets, strict=True)]) < 0.3
    )  # the seed matters
    clean = CORPUS.features["robot_a"]["clip00"]
    shifted = corrupt_clip(clean, Corruption("clip_offset", k), clip="walk7_subject2", seed=0, fps_hz=FPS_HZ)
    delta = clip_offset_frames(0, "walk7_subject2", k)
    assert np.array_equal(shifted[10:-10], clean[10 + delta : len(clean) - 10 + delta])


# ------------------------------------------------------------------------------ deployment regime
@pytest.mark.parametrize("delta", [-5, 3, 7])
def test_shift_is_recovered_exactly_by_the_phase_scan(trained, delta):
    clean = deploy(trained, Corruption("clean"))
    assert clean["phase_offset_global_frames"] == 0 and clean["alignment"] > 0.5
    assert clean["clips_recovered"] == clean["clips"] == len(CORPUS.validation_clips)  # 0 injected, 0 found
    shifted = deploy(trained, Corruption("shift", delta))
    assert shifted["phase_offset_global_frames"] == delta
    assert set(shifted["clip_phase_offsets"].values()) == {delta} and shifted["clips_recovered"] == shifted["clips"]
    assert shifted["alignment"] < clean["alignment"] - 0.05
    assert shifted["phase_cosine"] > clean["alignment"] - 0.03  # realigned, most of the loss comes back
    assert shifted["phase_cosine"] == pytest.approx(shifted["phase_cosine_global"], abs=1e-12)  # one offset


def test_per_clip_offsets_are_found_clip_by_clip(trained):
    clean = deploy(trained, Corruption("clean"))
    point = deploy(trained, Corruption("clip_offset", 6))
    injected = point["clip_offsets_injected"]
    assert len(set(injected.values())) == len(injected)  # the clips got different offsets
    assert point["clip_phase_offsets"] == injected and point["clips_recovered"] == len(CORPUS.validation_clips)
    # back-shifting each clip by its own phase brings the cosine back to the clean level; one global
    # offset cannot
    assert point["phase_cosine"] > clean["alignment"] - 0.03
    assert point["phase_cosine_global"] < point["phase_cosine"] - 0.005  # offsets -2 and 0: one clip stays 2 off


def test_per_clip_phase_recovery_is_exact_when_labels_are_a_known_function_of_the_frames():
    """Labels f(frames) and predictions f(corrupted frames): every offset found, cos@phase = clean exactly."""
    rng = np.random.default_rng(5)
    mix = rng.normal(size=(NUM_SLOTS, 256))

    def f(frames):
        y = np.tanh(frames[:, JOINT_POS].astype(np.float64) @ mix)
        return 16 * y / np.linalg.norm(y, axis=1, keepdims=True)

    clips = sorted(CORPUS.labels)
    frames = {c: CORPUS.features["robot_a"][c] for c in clips}
    labels = [f(frames[c]) for c in clips]
    clean = mean_cosine(np.concatenate([f(frames[c]) for c in clips]), np.concatenate(labels))
    k = 8
    corruption = Corruption("clip_offset", k)
    injected = injected_offsets(corruption, clips, seed=0)
    assert len(set(injected.values())) >= 4  # clips moved by different amounts
    predicted = [f(corrupt_clip(frames[c], corruption, clip=c, seed=0, fps_hz=FPS_HZ)) for c in clips]
    phase = phase_scan_clips(predicted, labels, max_offset=k + 2)
    assert dict(zip(clips, phase.clip_offsets, strict=True)) == injected
    assert phase.cosine_per_clip == pytest.approx(clean, abs=1e-12) and clean == pytest.approx(1.0, abs=1e-9)
    assert phase.cosine_global < clean - 0.01  # the single corpus offset leaves clips misaligned
    assert mean_cosine(np.concatenate(predicted), np.concatenate(labels)) < phase.cosine_global


def test_grid_and_cli_grid_parsing():
    names = [
        p.name
        for p in grid_points(SweepParams(bias=(0.0, 2.0), noise_rad=(0.05,), shift_frames=(-2,), clip_offset_frames=()))
    ]
    assert names == ["clean", "bias__x0", "bias__x2", "noise__0.05", "shift__-2"]
    with pytest.raises(ConfigError, match="more than once"):
        grid_points(SweepParams(bias=(1.0, 1.0)))
    with pytest.raises(ValueError, match="whole number of frames"):
        Corruption("shift", 1.5)
    overrides = grid_overrides(["bias=0,1.5", "shift=-2,4"])
    assert overrides == {
        "sweep.bias": (0, 1.5),
        "sweep.noise_rad": (),
        "sweep.shift_frames": (-2, 4),
        "sweep.clip_offset_frames": (),
    }
    with pytest.raises(ConfigError, match="KIND one of"):
        grid_overrides(["jitter=1"])


# ----------------------------------------------------------------------- the stage, through the engine
class CatalogIngest(Stage):
    """``catalog.json`` with CORPUS' split (the ingest stage's stage-level output)."""

    name = "ingest"

    def units(self, ctx):
        return []

    def finalize(self, ctx, units, out_dir):
        rows = [{"clip": c, "split": "train", "fps": FPS_HZ} for c in CORPUS.train_clips]
        rows += [{"clip": c, "split": "validation", "fps": FPS_HZ} for c in CORPUS.validation_clips]
        (out_dir / "catalog.json").write_text(json.dumps({"clips": rows}))
        return {}


class CorpusAlign(Stage):
    """CORPUS' frames as the align stage's ``canonical.mcap`` per clip x robot."""

    name = "align"
    inputs = ("ingest",)

    def units(self, ctx):
        return [UnitSpec(unit_name(c, r)) for r in CORPUS.robots for c in sorted(CORPUS.labels)]

    def run_unit(self, ctx, unit, out_dir):
        clip, robot = unit.name.split("__")
        frames = CORPUS.features[robot][clip]
        times_ns = np.arange(len(frames), dtype=np.int64) * round(1e9 / FPS_HZ)
        write_canonical(out_dir / "canonical.mcap", frames, times_ns, {"clip": clip, "robot": robot})
        return {}


class CorpusLabel(Stage):
    """CORPUS' latents as the label stage's ``labels.mcap`` per clip."""

    name = "label"
    inputs = ("ingest",)

    def units(self, ctx):
        return [UnitSpec(c) for c in sorted(CORPUS.labels)]

    def run_unit(self, ctx, unit, out_dir):
        from crossbfm.bfm.labels_io import write_latent_labels

        write_latent_labels(out_dir / "labels.mcap", CORPUS.labels[unit.name], FPS_HZ, {"clip": unit.name})
        return {}


GRAPH = StageGraph((CatalogIngest, CorpusAlign, CorpusLabel, EncoderStage, SweepStage))
GRID = {"sweep.bias": [0.0, 8.0], "sweep.noise_rad": [0.2], "sweep.shift_frames": [4], "sweep.clip_offset_frames": [3]}


def run_sweep(workspace, **overrides):
    from crossbfm.pipeline.api import run

    return run(until="sweep", workspace=workspace, overrides={**TINY_ENCODER, **GRID, **overrides}, graph=GRAPH, jobs=1)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep_ws")
    report = run_sweep(path)
    assert report.stages["sweep"]["status"] == "built" and report.stages["sweep"]["units_built"] == 6
    return path


def sweep_entry(workspace, **overrides):
    from crossbfm.pipeline.api import open_pipeline

    return open_pipeline(workspace, overrides={**TINY_ENCODER, **GRID, **overrides}, graph=GRAPH).entry("sweep")


def test_stage_writes_the_table_csv_and_plot(workspace):
    entry = sweep_entry(workspace)
    with open(entry.file("corruption.csv"), newline="") as f:
        table = list(csv.DictReader(f))
    assert tuple(table[0]) == COLUMNS
    assert [r["corruption"] for r in table] == [
        "clean",
        "bias__x0",
        "bias__x8",
        "noise__0.2",
        "shift__4",
        "clip_offset__3",
    ]
    rows = {r["corruption"]: r for r in table}
    assert all(r[c] == "" for r in table for c in TRACKING_COLUMNS)  # this graph reads no tracker
    assert float(rows["clean"]["gap_remaining"]) == 1.0 and rows["bias__x0"]["alignment"] == rows["clean"]["alignment"]
    assert int(rows["shift__4"]["phase_offset_global_frames"]) == 4
    assert rows["shift__4"]["clip_phase_histogram"] == "4:2" and rows["shift__4"]["clips_recovered"] == "2"
    injected = {c: clip_offset_frames(0, c, 3) for c in CORPUS.validation_clips}
    per_clip = rows["clip_offset__3"]
    assert per_clip["clips"] == "2" and float(per_clip["phase_cosine"]) >= float(per_clip["phase_cosine_global"])
    with open(entry.file("corruption_clips.csv"), newline="") as f:
        clips = [r for r in csv.DictReader(f) if r["corruption"] == "clip_offset__3"]
    assert {r["clip"]: int(r["offset_injected_frames"]) for r in clips} == injected
    found = [int(r["phase_offset_frames"]) for r in clips]
    assert int(per_clip["clips_recovered"]) == sum(f == injected[r["clip"]] for f, r in zip(found, clips, strict=True))
    assert float(rows["shift__4"]["gap_remaining"]) < 0.95 and float(rows["noise__0.2"]["gap_remaining"]) < 0.95
    assert rows["bias__x8"]["magnitude_unit"] == "x 0.027 rad rms"
    markdown = entry.file("corruption.md").read_text()
    clean_row = next(line for line in markdown.splitlines() if line.startswith("| clean | 0 | "))
    assert abs(float(clean_row.split("|")[3]) - float(rows["clean"]["alignment"])) <= 1e-4  # the CSV's figure
    assert (
        "| bias__x8 | 8 x 0.027 rad rms |" in markdown
        and "Tracking: no tracker" in markdown
    )
    png = entry.file("corruption.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000
    # rendering is deterministic: the same rows give the same bytes
    points = [entry.unit(n)["metrics"] for n in entry.unit_names]
    write_plot(sweep_rows(points), workspace / "again.png")
    assert (workspace / "again.png").read_bytes() == png
    assert entry.metrics["points"]["shift__4"]["phase_offset_global_frames"] == 4
    assert entry.metrics["tracking"].startswith("no tracker")


def test_rerun_reuses_points_and_an_added_point_runs_alone(workspace):
    from crossbfm.pipeline.api import run

    assert run_sweep(workspace).stages["sweep"]["status"] == "cached"
    before = sweep_entry(workspace).manifest
    forced = run(
        until="sweep", force=("sweep",), workspace=workspace, overrides={**TINY_ENCODER, **GRID}, graph=GRAPH, jobs=1
    )
    assert forced.stages["sweep"]["units_built"] == 6
    after = sweep_entry(workspace).manifest  # rebuilt from scratch: byte-identical files
    assert after["outputs"] == before["outputs"]
    assert [u["outputs"] for u in after["units"]] == [u["outputs"] for u in before["units"]]
    report = run_sweep(workspace, **{"sweep.shift_frames": [4, -2]})
    assert (report.stages["sweep"]["units_built"], report.stages["sweep"]["units_reused"]) == (1, 6)
    assert report.stages["sweep"]["metrics"]["points"]["shift__-2"]["phase_offset_global_frames"] == -2
    # the other robot is another set of points; switching back reuses the first set
    report = run_sweep(workspace, **{"sweep.robot": "robot_b"})
    assert report.stages["sweep"]["units_built"] == 6 and report.stages["sweep"]["metrics"]["robot"] == "robot_b"
    assert run_sweep(workspace).stages["sweep"]["status"] == "cached"


def test_bad_sweep_configuration_is_refused_before_work(workspace, tmp_path):
    from crossbfm.errors import InputError
    from crossbfm.pipeline.stage import StageContext, StageEntry

    with pytest.raises(ConfigError, match="max_phase_offset_frames=2 cannot find"):
        run_sweep(workspace, **{"sweep.max_phase_offset_frames": 2})
    with pytest.raises(ConfigError, match=r"sweep.robot 'robot_z' .*\['robot_a', 'robot_b'\]"):
        run_sweep(workspace, **{"sweep.robot": "robot_z"})
    per_robot_only = {"params": {}, "units": [{"name": "per_robot__robot_a", "key": "k", "metrics": {}}]}
    inputs = {name: StageEntry(name, "k", tmp_path, tmp_path, per_robot_only) for name in SweepStage.inputs}
    with pytest.raises(InputError, match="needs the encoder stage's 'unified' variant"):
        SweepStage().validate(StageContext(params=SweepParams(), inputs=inputs, workspace=tmp_path))


def test_training_regime_retrains_with_one_robot_corrupted(workspace):
    grid = {"sweep.bias": [], "sweep.noise_rad": [0.3], "sweep.shift_frames": [], "sweep.clip_offset_frames": [3]}
    report = run_sweep(workspace, **{"sweep.regime": "train", **grid})
    assert report.stages["sweep"]["units_built"] == 3
    entry = sweep_entry(workspace, **{"sweep.regime": "train", **grid})
    clean, noisy, offset = (entry.unit(n)["metrics"] for n in ("clean", "noise__0.3", "clip_offset__3"))
    # the per-clip recovery is scored in this regime too: every clip's phase found and counted
    assert clean["clips_recovered"] == clean["clips"] == 2 and set(clean["clip_phase_offsets"].values()) == {0}
    assert offset["clip_offsets_injected"] == {c: clip_offset_frames(0, c, 3) for c in CORPUS.validation_clips}
    assert offset["clips_recovered"] == sum(
        offset["clip_phase_offsets"][c] == o for c, o in offset["clip_offsets_injected"].items()
    )
    unified = report.stages["encoder"]["metrics"]["alignment"]
    # the clean retraining repeats the encoder stage's own training (same configuration and seed)
    assert clean["alignment"] == pytest.approx(unified["robot_a"], abs=1e-5)
    assert clean["alignment_others"]["robot_b"] == pytest.approx(unified["robot_b"], abs=1e-5)
    assert (entry.unit_dir("noise__0.3") / "encoder.safetensors").is_file()
    assert noisy["alignment"] < clean["alignment"]
    assert not any((workspace / "resume" / "sweep").glob("*/*.safetensors"))


GRAPH_STAGES = GRAPH.stages


def test_cli_sweep_corruption_runs_the_sweep_graph(workspace):
    from typer.testing import CliRunner

    from crossbfm.pipeline.cli import app

    sets = [arg for key, value in TINY_ENCODER.items() for arg in ("--set", f"{key}={json.dumps(value)}")]
    grid = ["--grid", "bias=0,8", "--grid", "noise=0.2", "--grid", "shift=4", "--grid", "clip_offset=3"]
    args = ["sweep", "corruption", "--graph", "test_sweeps:GRAPH_STAGES", "-w", str(workspace), "--robot", "robot_a"]
    result = CliRunner().invoke(app, args + sets + grid)
    assert result.exit_code == 0, result.output
    assert "| shift__4 | 4 frames |" in result.output and "corruption.png" in result.output
    result = CliRunner().invoke(app, args + sets + ["--regime", "online"])
    assert isinstance(result.exception, ConfigError) and "'deploy', 'train'" in str(result.exception)


@pytest.mark.slow
def test_sweep_on_the_embedded_default_pipeline(tmp_path_factory):
    """The whole chain on a tiny embedded corpus: ingest .. encoder, then a deployment sweep of t1."""
    from crossbfm.pipeline.api import run
    from crossbfm.sweeps.graph import sweep_graph

    overrides = {
        "ingest.duration_s": 60.0,
        "ingest.clips_per_behaviour": 2,
        "retarget.robots": ["g1", "t1"],
        "label.fb_steps": 200,
        **{**TINY_ENCODER, "encoder.epochs": 20, "encoder.validate_every_epochs": 20},
        "sweep.robot": "t1",
        **{**GRID, "sweep.shift_frames": [3]},
    }
    report = run(
        until="sweep", workspace=tmp_path_factory.mktemp("embedded"), overrides=overrides, graph=sweep_graph(), jobs=1
    )
    points = report.metrics("sweep")["points"]
    assert list(points) == ["clean", "bias__x0", "bias__x8", "noise__0.2", "shift__3", "clip_offset__3"]
    assert points["bias__x0"] == points["clean"]
    assert points["shift__3"]["alignment"] < points["clean"]["alignment"]
    assert points["shift__3"]["phase_offset_global_frames"] == 3 and points["shift__3"]["clips_recovered"] > 0
