"""Training stages run data-parallel by the pipeline: ``<stage>.processes=2`` makes each unit a
torchrun group of two gloo processes; the driver publishes rank 0's folder once, the store verifies
clean, and the trained model scores as one process trained with the doubled batch does (to float
rounding: the weights themselves may differ in parameters whose gradient is zero, such as attention
key biases, where AdamW turns rounding noise into full-size steps)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from flow_stages import STAGES as FLOW_STAGES
from flow_stages import SyntheticAlign, SyntheticIngest, SyntheticLabel

import crossbfm.pipeline as pipeline
from crossbfm.errors import ConfigError
from crossbfm.pipeline.cli_options import processes_overrides
from crossbfm.pipeline.executor import UnitTask, execute_unit
from crossbfm.pipeline.registry import StageGraph
from crossbfm.pipeline.stage import Params, StageContext, UnitSpec
from crossbfm.pipeline.store import Store
from crossbfm.stages.encoder import EncoderStage

ENCODER = {
    "graph": StageGraph((SyntheticIngest, SyntheticAlign, SyntheticLabel, EncoderStage)),
    "scores": ("train_loss", "alignment_mean", "optimizer_steps"),
    "batch": "encoder.batch_windows",
    "tiny": {
        "encoder.hidden": 32,
        "encoder.layers": 1,
        "encoder.heads": 4,
        "encoder.epochs": 2,
        "encoder.window_frames": 32,
        "encoder.context_frames": 32,
        "encoder.learning_rate": 3e-3,
        "encoder.threads": 1,
        "encoder.device": "cpu",
    },
}
FLOW = {
    "graph": StageGraph(FLOW_STAGES),
    "scores": ("train_loss", "held_out_loss", "train_chunks_seen"),
    "batch": "flow.batch_chunks",
    "tiny": {
        "flow.width": 32,
        "flow.layers": 1,
        "flow.heads": 4,
        "flow.epochs": 2,
        "flow.steps_per_epoch": 2,
        "flow.learning_rate": 3e-3,
        "flow.eval_frames": 70,
        "flow.sample_steps": 3,
        "flow.threads": 1,
        "flow.device": "cpu",
    },
}


def _build(case, workspace, **overrides):
    """Run up to the case's training stage; the report and the folder of its one unit."""
    stage, overrides = case["batch"].partition(".")[0], {**case["tiny"], **overrides}
    report = pipeline.run(stage, workspace=workspace, graph=case["graph"], overrides=overrides, jobs=1)
    (unit,) = pipeline.show(stage, workspace=workspace, overrides=overrides, graph=case["graph"])["units"]
    return report.stages[stage], Store(workspace).unit_dir(stage, unit["key"])


@pytest.mark.parametrize(
    "case",
    [
        pytest.param(ENCODER, id="encoder"),
        # the same path through the flow stage, about as long again (50-130 s on the loaded machine)
        pytest.param(FLOW, id="flow", marks=pytest.mark.slow),
    ],
)
def test_two_processes_publish_once_what_one_process_trains_with_the_doubled_batch(tmp_path, case):
    stage = case["batch"].partition(".")[0]
    built, pair = _build(case, tmp_path / "pair", **{f"{stage}.processes": 2, case["batch"]: 4})
    assert built["units_built"] == 1
    assert [p.name for p in pair.parent.iterdir()] == [pair.name]  # one unit folder, rank 0's
    assert pipeline.verify(tmp_path / "pair", graph=case["graph"]) == {}
    assert not list(Store(tmp_path / "pair").tmp.glob("*"))  # no rank's folder or job left behind
    with pytest.raises(ConfigError, match=f"{stage}.processes=0 must be >= 1"):  # before any training
        _build(case, tmp_path / "pair", **{f"{stage}.processes": 0})
    _, single = _build(case, tmp_path / "single", **{case["batch"]: 8})
    trained, reference = (json.loads((unit / "metrics.json").read_text()) for unit in (pair, single))
    for score in case["scores"]:
        assert trained[score] == pytest.approx(reference[score], rel=1e-5), score


@pytest.mark.slow  # two more 2-process trainings (about a minute on the loaded 2-core machine)
def test_a_fixed_world_size_gives_byte_identical_units(tmp_path):
    pair = {"encoder.processes": 2, "encoder.batch_windows": 4}
    first, second = (_build(ENCODER, tmp_path / name, **pair)[1] for name in ("first", "second"))
    assert first.name == second.name  # the same key
    assert (
        json.loads((first / "unit.json").read_text())["outputs"]
        == json.loads((second / "unit.json").read_text())["outputs"]
    )


def test_a_run_started_by_torchrun_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ConfigError, match="started by torchrun.*--nproc N"):
        pipeline.run("encoder", workspace=tmp_path, graph=ENCODER["graph"], overrides=ENCODER["tiny"])


def test_nproc_sets_the_processes_of_each_training_stage():
    assert processes_overrides(None, 4) == {"encoder.processes": 4, "flow.processes": 4}


def test_a_failing_rank_fails_the_unit_with_its_message_and_publishes_nothing(tmp_path, monkeypatch):
    tests = Path(__file__).parent  # the ranks import the toy stage from here
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(tests), os.environ.get("PYTHONPATH")])))
    context = StageContext(params=Params(), inputs={}, workspace=tmp_path)
    task = UnitTask("toy_stages.data_parallel:FailingRankStage", context, UnitSpec("one"), "k" * 64, tmp_path)
    outcome = execute_unit(task)
    assert outcome.record is None and not outcome.unexpected
    assert outcome.error == "RankFailed: rank 1 of 2: unit 'one': rank 1 cannot read its share"
    store = Store(tmp_path)
    assert not store.unit_dir("ranks", task.key).exists()
    assert not list(store.tmp.glob("*"))
