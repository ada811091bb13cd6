"""Training stages run data-parallel by the pipeline: ``encoder.processes=2`` makes the unit a
torchrun group of two gloo processes; the driver publishes rank 0's folder once, the store verifies
clean, and the weights equal those of one process trained with the doubled batch."""

from __future__ import annotations

import json

import pytest
import torch
from flow_stages import SyntheticAlign, SyntheticIngest, SyntheticLabel
from safetensors.torch import load_file

import crossbfm.pipeline as pipeline
from crossbfm.errors import ConfigError
from crossbfm.pipeline.cli_options import processes_overrides
from crossbfm.pipeline.registry import StageGraph
from crossbfm.pipeline.store import Store
from crossbfm.stages.encoder import EncoderStage

GRAPH = StageGraph((SyntheticIngest, SyntheticAlign, SyntheticLabel, EncoderStage))
TINY = {
    "encoder.hidden": 32,
    "encoder.layers": 1,
    "encoder.heads": 4,
    "encoder.epochs": 2,
    "encoder.window_frames": 32,
    "encoder.context_frames": 32,
    "encoder.learning_rate": 3e-3,
    "encoder.threads": 1,
    "encoder.device": "cpu",
}


def _build(workspace, **overrides):
    report = pipeline.run("encoder", workspace=workspace, graph=GRAPH, overrides={**TINY, **overrides}, jobs=1)
    (unit,) = pipeline.show("encoder", workspace=workspace, overrides={**TINY, **overrides}, graph=GRAPH)["units"]
    return report, Store(workspace).unit_dir("encoder", unit["key"])


def test_two_processes_publish_once_what_one_process_trains_with_the_doubled_batch(tmp_path):
    report, pair = _build(tmp_path / "pair", **{"encoder.processes": 2, "encoder.batch_windows": 4})
    assert report.stages["encoder"]["units_built"] == 1
    assert [p.name for p in pair.parent.iterdir()] == [pair.name]  # one unit folder, rank 0's
    assert pipeline.verify(tmp_path / "pair", graph=GRAPH) == {}
    assert not list(Store(tmp_path / "pair").tmp.glob("*"))  # no rank's folder or job left behind
    with pytest.raises(ConfigError, match="encoder.processes=0 must be >= 1"):  # before any training
        pipeline.run("encoder", workspace=tmp_path / "pair", graph=GRAPH, overrides={**TINY, "encoder.processes": 0})
    _, single = _build(tmp_path / "single", **{"encoder.batch_windows": 8})
    weights, reference = load_file(pair / "encoder.safetensors"), load_file(single / "encoder.safetensors")
    assert weights.keys() == reference.keys()
    for name, tensor in reference.items():
        torch.testing.assert_close(weights[name], tensor, rtol=1e-4, atol=1e-5, msg=name)
    trained = json.loads((pair / "metrics.json").read_text())
    assert trained["optimizer_steps"] == json.loads((single / "metrics.json").read_text())["optimizer_steps"]


def test_a_run_started_by_torchrun_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ConfigError, match="started by torchrun.*--nproc N"):
        pipeline.run("encoder", workspace=tmp_path, graph=GRAPH, overrides=TINY)


def test_nproc_sets_the_processes_of_each_training_stage():
    assert processes_overrides(None, 4) == {"encoder.processes": 4, "flow.processes": 4}
