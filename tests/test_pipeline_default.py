"""The embedded default pipeline end to end (ingest -> encoder) on a small configuration.

Runs the real `pipeline` command, then the Python API with one worker in a second workspace:
same configuration and seeds must give byte-identical artifacts whatever the executor.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

STAGES = ("ingest", "retarget", "align", "label", "encoder")
OVERRIDES = {
    "ingest.duration_s": 120.0,
    "ingest.clips_per_behaviour": 2,
    "ingest.clips": ("walk*", "run*", "jump*", "idle*"),
    "retarget.robots": ("g1", "t1", "h1"),
    "label.fb_steps": 150,
    "label.fb_batch_size": 128,
    "encoder.epochs": 40,
    "encoder.hidden": 64,
    "encoder.layers": 2,
    "encoder.heads": 4,
    "encoder.batch_windows": 8,
    "encoder.validate_every_epochs": 20,
}


def _set_args() -> list[str]:
    args = []
    for key, value in OVERRIDES.items():
        text = ",".join(value) if isinstance(value, tuple) else str(value)
        args += ["--set", f"{key}={text}"]
    return args


def _cli(workspace: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "CROSSBFM_ROBOT_PATH"}  # the embedded default only
    cmd = [sys.executable, "-m", "crossbfm.pipeline.cli", *args, "-w", str(workspace)]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)


def _stage_lines(stderr: str) -> dict[str, str]:
    states = {}
    for line in stderr.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0] in STAGES and parts[1] in ("built", "cached"):
            states[parts[0]] = parts[1]
    return states


def _manifests(workspace: Path) -> dict[str, dict]:
    found = {}
    for path in sorted((workspace / "store").glob("*/*/manifest.json")):
        manifest = json.loads(path.read_text())
        manifest.pop("run")
        found[manifest["stage"]] = manifest
    return found


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    workspace = tmp_path_factory.mktemp("default")
    result = _cli(workspace, "run", "--until", "encoder", "-j", "2", *_set_args())
    assert result.returncode == 0, result.stderr[-3000:]
    assert _stage_lines(result.stderr) == {s: "built" for s in STAGES}
    return workspace


def test_rerun_is_fully_cached_and_verifies(built):
    again = _cli(built, "run", "--until", "encoder", *_set_args())
    assert again.returncode == 0, again.stderr
    assert _stage_lines(again.stderr) == {s: "cached" for s in STAGES}
    status = _cli(built, "status", *_set_args())
    fresh = set()
    for line in status.stdout.splitlines():  # rows of the status table: │ stage │ status │ key │ why │
        cells = [cell.strip() for cell in line.strip().strip("│").split("│")]
        if len(cells) >= 2 and cells[1] == "fresh":
            fresh.add(cells[0])
    assert set(STAGES) <= fresh, status.stdout
    assert _cli(built, "verify").returncode == 0


def test_python_api_with_one_worker_gives_byte_identical_artifacts(built, tmp_path):
    import crossbfm.pipeline as pipeline

    report = pipeline.run(until="encoder", workspace=tmp_path, overrides=OVERRIDES, jobs=1)
    assert [report.stages[s]["status"] for s in STAGES] == ["built"] * 5
    assert _manifests(tmp_path) == _manifests(built)  # keys, parameters, every output's sha256, metrics


def test_metrics_are_plausible(built):
    manifests = _manifests(built)
    scales = manifests["align"]["metrics"]["scale_m"]
    assert set(scales) == {"g1", "t1", "h1"}
    assert 0.6 < scales["g1"] < 0.85 and scales["h1"] > scales["g1"]  # the H1 is the tallest of the three
    for unit in manifests["retarget"]["units"]:
        assert unit["metrics"]["joint_limit_violations"] == 0, unit["name"]

    encoder = manifests["encoder"]["metrics"]
    for robot in ("g1", "t1", "h1"):
        # a tiny budget (40 epochs, H=64, 2 min of motion; about 0.24 here against 0.04 random), but
        # the encoder must clearly beat the random-latent baseline on held-out clips
        assert encoder["alignment"][robot] > encoder["alignment_random"][robot] + 0.15, encoder
