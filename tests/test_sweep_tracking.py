"""The corruption sweep's closed-loop tracking columns: feeds, gap closed, and the stage with a real tracker.

The stage test runs the real graph (ingest .. tracker, then the sweep) on the small real store of
``viewer_release_store`` with a tiny G1 tracker (8 envs x 2 PPO iterations): it shows the wiring
and the bookkeeping (which graph, which units, what is cached), not tracking quality.
"""

from __future__ import annotations

import csv
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from crossbfm.sweeps.report import gap_closed, sweep_rows
from crossbfm.sweeps.tracking import latent_feeds

sys.path.insert(0, str(Path(__file__).parent))
from viewer_release_store import OVERRIDES, small_store  # noqa: E402


def _point(name: str, kind: str, magnitude: float, alignment: float) -> dict:
    return {
        "corruption": name,
        "kind": kind,
        "magnitude": magnitude,
        "robot": "g1",
        "regime": "deploy",
        "alignment": alignment,
        "alignment_random": 0.1,
        "clip_phase_offsets": {"a": 0, "b": 0},
    }


def _feed(joint_mae_rad: float) -> dict:
    return {"joint_mae_rad": joint_mae_rad, "mpjpe_local_m": joint_mae_rad / 10, "fall_rate": 0.5}


def test_gap_closed_of_every_point_is_measured_against_the_clean_points_baselines():
    points = [
        _point("clean", "clean", 0, 0.6),
        _point("shift__4", "shift", 4, 0.4),
        _point("noise__0.1", "noise", 0.1, 0.5),
    ]
    tracking = {
        "clean": {"feeds": {"oracle": _feed(0.10), "random_held": _feed(0.50), "encoder": _feed(0.20)}},
        "shift__4": {"feeds": {"encoder": _feed(0.30)}},
    }
    rows = {r["corruption"]: r for r in sweep_rows(points, tracking)}
    assert rows["clean"]["tracking_gap_closed"] == pytest.approx((0.50 - 0.20) / (0.50 - 0.10))
    assert rows["shift__4"]["tracking_gap_closed"] == pytest.approx((0.50 - 0.30) / (0.50 - 0.10))
    assert rows["shift__4"]["tracking_joint_mae_rad"] == 0.30 and rows["shift__4"]["tracking_mpjpe_local_m"] == 0.03
    assert rows["shift__4"]["tracking_joint_mae_oracle_rad"] == 0.10
    assert rows["shift__4"]["tracking_joint_mae_random_rad"] == 0.50
    assert rows["noise__0.1"]["tracking_joint_mae_rad"] is None and rows["noise__0.1"]["tracking_gap_closed"] is None
    assert gap_closed(0.3, 0.3, 0.2) is None  # oracle and random tie: nothing to close
    assert all(r["tracking_joint_mae_rad"] is None for r in sweep_rows(points))  # no tracker


def test_latent_feeds_hold_one_random_direction_per_clip_beside_the_oracle():
    rng = np.random.default_rng(0)
    oracle = [rng.normal(size=(n, 256)).astype(np.float32) for n in (30, 45)]
    inferred = [z + 0.1 for z in oracle]
    feeds = latent_feeds(inferred, oracle, baselines=True, seed=3)
    assert set(feeds) == {"encoder", "oracle", "random_held"}
    np.testing.assert_array_equal(feeds["encoder"], np.concatenate(inferred))
    np.testing.assert_array_equal(feeds["oracle"], np.concatenate(oracle))
    held = feeds["random_held"]
    assert held.shape == (75, 256) and np.allclose(np.linalg.norm(held, axis=1), 16.0, atol=1e-4)
    assert (held[:30] == held[0]).all() and (held[30:] == held[30]).all() and not np.allclose(held[0], held[30])
    np.testing.assert_array_equal(held, latent_feeds(inferred, oracle, baselines=True, seed=3)["random_held"])
    assert set(latent_feeds(inferred, oracle, baselines=False, seed=3)) == {"encoder"}
    with pytest.raises(ValueError, match="clip 1: inferred latents"):
        latent_feeds([inferred[0], inferred[1][:-1]], oracle, baselines=False, seed=3)


TRACKING = {
    **OVERRIDES,
    "tracker.robots": ("g1",),
    "tracker.conditioning": ("latent",),
    "tracker.num_envs": 8,
    "tracker.iterations": 2,
    "sweep.robot": "g1",
    "sweep.bias": (),
    "sweep.noise_rad": (),
    "sweep.shift_frames": (2,),
    "sweep.clip_offset_frames": (),
    "sweep.tracking_device": "cpu",
}


@pytest.mark.slow
def test_sweep_fills_the_tracking_columns_once_a_tracker_is_up_to_date(tmp_path_factory):
    pytest.importorskip("mjlab", reason="mjlab (the tracker's simulator) is not installed")
    import crossbfm.pipeline as pipeline
    from crossbfm.sweeps.graph import SWEEP_STAGES, SWEEP_TRACKING_STAGES, corruption_pipeline, sweep_graph

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(
            "WARP_CACHE_PATH", os.environ.get("WARP_CACHE_PATH", str(Path.home() / ".cache" / "crossbfm" / "warp"))
        )
        workspace = small_store(tmp_path_factory.mktemp("sweep_tracking_store")).workspace

        def open_graph(graph):
            return pipeline.open_pipeline(workspace, overrides=TRACKING, graph=graph)

        # no tracker yet: the plain sweep, its tracking columns empty and saying so
        plain = corruption_pipeline(open_graph)
        assert plain.graph.stages == SWEEP_STAGES
        report = plain.run(until="sweep", jobs=1)
        assert report.stages["sweep"]["metrics"]["tracking"].startswith("no tracker")

        open_graph(sweep_graph(tracking=True)).run(until="tracker", jobs=1)  # trains the tiny G1 tracker
        chosen = corruption_pipeline(open_graph)
        assert chosen.graph.stages == SWEEP_TRACKING_STAGES
        assert corruption_pipeline(open_graph, tracking=False).graph.stages == SWEEP_STAGES
        report = chosen.run(until="sweep", jobs=1)
        sweep = report.stages["sweep"]
        # the grid points' own units are reused; only the tracking units run
        assert (sweep["units_built"], sweep["units_reused"]) == (2, 2)
        assert "g1__latent__seed0" in sweep["metrics"]["tracking"] and "smoke budget" in sweep["metrics"]["tracking"]
        entry = chosen.entry("sweep")
        assert sorted(entry.unit_names) == ["clean", "clean__tracking", "shift__2", "shift__2__tracking"]
        clean = entry.unit("clean__tracking")["metrics"]
        assert set(clean["feeds"]) == {"oracle", "random_held", "encoder"}
        assert set(entry.unit("shift__2__tracking")["metrics"]["feeds"]) == {"encoder"}
        per_clip = json.loads((entry.unit_dir("shift__2__tracking") / "tracking.json").read_text())["encoder"]
        assert [c["clip"] for c in per_clip["per_clip"]] == entry.unit("shift__2__tracking")["metrics"]["clips"]
        for feed in clean["feeds"].values():
            assert (
                feed["clips"] == 2 and feed["steps"] > 0 and feed["joint_mae_rad"] > 0 and 0 <= feed["fall_rate"] <= 1
            )
        with open(entry.file("corruption.csv"), newline="") as f:
            rows = {r["corruption"]: r for r in csv.DictReader(f)}
        oracle, random = (clean["feeds"][k]["joint_mae_rad"] for k in ("oracle", "random_held"))
        for name in ("clean", "shift__2"):
            inferred = entry.unit(f"{name}__tracking")["metrics"]["feeds"]["encoder"]["joint_mae_rad"]
            assert float(rows[name]["tracking_joint_mae_rad"]) == pytest.approx(inferred, abs=1e-6)
            assert float(rows[name]["tracking_gap_closed"]) == pytest.approx(
                (random - inferred) / (random - oracle), abs=1e-5
            )
        assert "Tracking: tracker `g1__latent__seed0`" in entry.file("corruption.md").read_text()
