"""The flow stage and ``pipeline generate`` as real pipeline processes on a synthetic corpus.

The graph (:mod:`flow_stages`) publishes real catalog, canonical and labels files; the flow stage
trains a tiny model on them (a plumbing budget, not a trained generator), and ``pipeline
generate`` writes a latent stream that :func:`read_latent_labels` (what the trackers read) takes.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_procs import ForkServer

from crossbfm.bfm.labels_io import read_labels_metadata, read_latent_labels
from crossbfm.datasets.mcap_io import McapReader
from crossbfm.flow.dataset import clip_mode

GRAPH = "flow_stages:STAGES"
TINY = [
    "flow.width=32",
    "flow.layers=1",
    "flow.heads=4",
    "flow.epochs=2",
    "flow.steps_per_epoch=2",
    "flow.batch_chunks=4",
    "flow.eval_frames=70",
    "flow.sample_steps=3",
    "flow.threads=1",
    "flow.device=cpu",
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    server = ForkServer(tmp_path_factory.mktemp("flow_cli"))
    yield server
    server.close()


@pytest.fixture(scope="module")
def workspace(server, tmp_path_factory):
    folder = tmp_path_factory.mktemp("flow_ws")
    args = ["--workspace", str(folder), "--graph", GRAPH] + [a for s in TINY for a in ("--set", s)]
    result = server.run("run", *args, "--quiet")
    assert result.returncode == 0, result
    return folder, args


def test_modes_are_parsed_from_lafan_clip_names():
    assert clip_mode("walk1_subject1") == "walk"
    assert clip_mode("fallAndGetUp2_subject3") == "fallAndGetUp"
    assert clip_mode("clip00") is None and clip_mode("walk_subject1") is None


@pytest.mark.slow  # trains a tiny flow model in a real workspace (6 min on a loaded 2-core machine)
def test_stage_trains_and_writes_its_files(server, workspace):
    folder, args = workspace
    shown = server.run("show", "flow", "--json", *args)
    assert shown.returncode == 0, shown
    info = json.loads(shown.stdout)
    unit = info["units"][0]
    assert unit["name"] == "generator"
    assert {o["path"] for o in unit["outputs"]} == {"flow.safetensors", "curves.mcap", "metrics.json"}
    metrics = unit["metrics"]
    assert metrics["modes"] == ["run", "walk"] and metrics["steps"] == 4 and metrics["width"] == 32
    evaluation = metrics["evaluation"]
    assert evaluation["held_out_clips"] == 2 and evaluation["stream_frames"] == 70
    for name in ("conditional", "unconditional", "shuffled"):
        assert -1.0 <= evaluation[name]["nn_cosine"] <= 1.0 and 0.0 <= evaluation[name]["probe_accuracy"] <= 1.0
    assert evaluation["real"]["smoothness"] > 0.9  # the synthetic clips are smooth
    assert info["metrics"]["held_out_loss"] == metrics["held_out_loss"] > 0
    store = folder / "store" / "flow" / "units" / unit["key"]
    with McapReader(store / "curves.mcap") as curves:
        rows = curves.read_arrays("/flow/train")
    assert list(rows["epoch"]) == [1, 2] and np.isfinite(rows["held_out_loss"]).all()
    rerun = server.run("run", *args, "--quiet")
    assert rerun.returncode == 0 and server.run("status", *args).stdout.count("fresh") == 4


@pytest.mark.slow  # trains a tiny flow model in a real workspace (6 min on a loaded 2-core machine)
def test_generate_writes_a_labels_stream_the_trackers_read(server, workspace, tmp_path):
    _, args = workspace
    out = tmp_path / "walk.mcap"
    result = server.run("generate", "--mode", "walk", "--seconds", "2", "--guidance", "2.5", "--out", str(out), *args)
    assert result.returncode == 0, result
    assert "60 frames" in result.stdout
    z = read_latent_labels(out)
    assert z.shape == (60, 256)
    np.testing.assert_allclose(np.linalg.norm(z, axis=1), 16.0, rtol=1e-5)
    meta = read_labels_metadata(out)
    assert meta["mode"] == "walk" and meta["source"] == "flow" and meta["fps"] == "30.0" and meta["frames"] == "60"
    again = tmp_path / "again.mcap"
    assert server.run("generate", "--mode", "walk", "--seconds", "2", "--out", str(again), *args).returncode == 0
    assert again.read_bytes() == out.read_bytes()  # deterministic
    continued = tmp_path / "continued.mcap"
    result = server.run(
        "generate", "--history-from", "walk1_subject1", "--seconds", "1", "--out", str(continued), *args
    )
    assert result.returncode == 0, result
    assert read_latent_labels(continued).shape == (30, 256)
    assert not np.array_equal(read_latent_labels(continued), z[:30])


@pytest.mark.slow  # trains a tiny flow model in a real workspace (6 min on a loaded 2-core machine)
def test_generate_refuses_bad_requests(server, workspace, tmp_path):
    _, args = workspace
    out = tmp_path / "x.mcap"
    bad_mode = server.run("generate", "--mode", "jump", "--out", str(out), *args)
    assert bad_mode.returncode == 2 and "mode 'jump'" in bad_mode.stderr and "'run', 'walk'" in bad_mode.stderr
    bad_clip = server.run("generate", "--history-from", "walk1_subjct1", "--out", str(out), *args)
    assert bad_clip.returncode == 2 and "did you mean 'walk1_subject1'" in bad_clip.stderr
    assert not out.exists()
    empty = server.run(
        "generate",
        "--mode",
        "walk",
        "--out",
        str(tmp_path / "w.mcap"),
        "--workspace",
        str(tmp_path / "none"),
        "--graph",
        GRAPH,
    )
    assert empty.returncode == 2 and "pipeline run --until flow" in empty.stderr


@pytest.mark.slow  # trains a tiny flow model in a real workspace (6 min on a loaded 2-core machine)
def test_view_shows_a_generated_stream(server, workspace, tmp_path):
    from crossbfm.pipeline.api import open_pipeline
    from crossbfm.pipeline.config import parse_override
    from crossbfm.viewer import load_view_stream, show_stream

    folder, args = workspace
    out = tmp_path / "run.mcap"
    assert server.run("generate", "--mode", "run", "--seconds", "1", "--out", str(out), *args).returncode == 0
    overrides = {f"{stage}.{param}": value for stage, param, value in map(parse_override, TINY)}
    view = load_view_stream(open_pipeline(folder, None, overrides, GRAPH), out)
    assert view.name == "generated_run" and view.num_frames == 30 and list(view.mode_cosine) == ["run", "walk"]
    z = read_latent_labels(out)
    expected = np.einsum("td,td->t", z[1:], z[:-1]) / 256.0
    np.testing.assert_allclose(view.frame_cosine[1:], expected, rtol=1e-5)
    assert all(np.all(c <= 1 + 1e-9) for c in view.mode_cosine.values())
    written = show_stream(view, tmp_path / "stream.rrd")
    assert written == tmp_path / "stream.rrd" and written.stat().st_size > 0
