"""The evaluate stage: tracking metrics by hand, the stage end to end on a small real store (goal
reaching, the encoder variants in closed loop and the viewer's rollout beside its reference
included), refusals."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mjlab", reason="mjlab (the tracker's simulator) is not installed")

import torch  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from crossbfm.errors import InputError  # noqa: E402
from crossbfm.evaluate.rollout import ClipResult, TrackerRollout, joint_mae, mpjpe_local, summarise  # noqa: E402
from crossbfm.robots import compile_robot  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from viewer_release_store import OVERRIDES, small_store  # noqa: E402

EVALUATE = {
    **OVERRIDES,
    "tracker.robots": ("g1", "t1"),
    "tracker.num_envs": 8,
    "tracker.iterations": 2,
    "evaluate.probe_epochs": 30,
    "evaluate.hold_steps": 40,
    "evaluate.goal_sequences": 1,
    "evaluate.goals_per_sequence": 2,
    "evaluate.goal_steps": 12,  # smoke trackers fall within a second: short goals get scored before that
    "evaluate.goal_transition_steps": 4,
    "evaluate.goal_window_steps": 5,
    "evaluate.tracking_max_steps": 10,  # 0.2 s of each 4 s clip: the bookkeeping, cheaply
    # a tiny variant set for the closed-loop variant columns: each 1-epoch variant trains in seconds
    "encoder.leave_one_robot_out": True,
    "encoder.data_fractions": (0.5,),
    "encoder.bidirectional": True,
}


def _wxyz(rotation: Rotation) -> np.ndarray:
    return np.roll(rotation.as_quat(), 1, axis=-1)


def test_joint_mae_and_mpjpe_local_equal_a_hand_computation():
    rng = np.random.default_rng(3)
    n, keys = 4, 5
    q, q_ref = rng.normal(size=(n, 7)), rng.normal(size=(n, 7))
    root, ref_root = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    rot, ref_rot = Rotation.random(n, random_state=1), Rotation.random(n, random_state=2)
    points, ref_points = rng.normal(size=(n, keys, 3)), rng.normal(size=(n, keys, 3))
    expected_mae = np.abs(q - q_ref).mean(axis=1)
    expected_mpjpe = np.array(
        [
            np.mean(
                np.linalg.norm(
                    rot[i].inv().apply(points[i] - root[i]) - ref_rot[i].inv().apply(ref_points[i] - ref_root[i]),
                    axis=1,
                )
            )
            for i in range(n)
        ]
    )

    def t(x):
        return torch.as_tensor(x, dtype=torch.float64)

    got_mae = joint_mae(t(q), t(q_ref)).numpy()
    got_mpjpe = mpjpe_local(t(root), t(_wxyz(rot)), t(points), t(ref_root), t(_wxyz(ref_rot)), t(ref_points)).numpy()
    np.testing.assert_allclose(got_mae, expected_mae, rtol=1e-12)
    np.testing.assert_allclose(got_mpjpe, expected_mpjpe, rtol=1e-9)
    # a robot that is the reference moved and turned rigidly has mpjpe_local 0
    moved = mpjpe_local(t(root + 1.0), t(_wxyz(rot)), t(points + 1.0), t(root), t(_wxyz(rot)), t(points)).numpy()
    np.testing.assert_allclose(moved, 0.0, atol=1e-12)


def test_summary_weights_clips_by_steps_and_counts_falls():
    results = [ClipResult("a", 100, False, 0.1, 0.02), ClipResult("b", 300, True, 0.5, 0.06)]
    summary = summarise(results)
    assert summary["steps"] == 400 and summary["fall_rate"] == 0.5
    assert summary["joint_mae_rad"] == pytest.approx((100 * 0.1 + 300 * 0.5) / 400)
    assert summary["mpjpe_local_m"] == pytest.approx((100 * 0.02 + 300 * 0.06) / 400)
    assert summarise(results, ["a"])["joint_mae_rad"] == pytest.approx(0.1)


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """The small store with tiny trackers (G1, T1) and the evaluate stage run on it."""
    import crossbfm.pipeline as pipeline

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(
            "WARP_CACHE_PATH", os.environ.get("WARP_CACHE_PATH", str(Path.home() / ".cache" / "crossbfm" / "warp"))
        )
        store = small_store(tmp_path_factory.mktemp("evaluate_store"))
        pipeline.run(until="evaluate", workspace=store.workspace, overrides=EVALUATE, jobs=1)
        yield pipeline.open_pipeline(store.workspace, overrides=EVALUATE)


def test_evaluate_writes_every_table_with_its_budget(evaluated):
    entry = evaluated.entry("evaluate")
    names = set(entry.unit_names)
    for robot in ("g1", "t1"):
        assert {f"{robot}__probe", f"{robot}__latent__seed0__tracking", f"{robot}__joint__seed0__tracking"} <= names
        for mode in ("reward", "goal"):  # prompting needs the latent-conditioned tracker
            assert f"{robot}__latent__seed0__{mode}" in names and f"{robot}__joint__seed0__{mode}" not in names
    report = entry.file("report.md").read_text()
    for heading in (
        "## Tracking, validation clips",
        "## Tracking, train clips",
        "## Generalisation",
        "## Goal reaching",
        "## Reward prompting",
        "## Decoding probe",
    ):
        assert heading in report
    assert "8 envs x 2 iterations = 384 env steps, cpu (smoke budget" in report
    assert entry.file("learning_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    tracking = json.loads((entry.unit_dir("g1__latent__seed0__tracking") / "metrics.json").read_text())
    assert set(tracking["feeds"]) == {"oracle", "encoder", "random_held", "random_shuffled"}
    for feed in tracking["feeds"].values():
        for split in ("train", "validation"):
            figures = feed[split]
            assert figures["clips"] == 2 and figures["steps"] > 0
            assert 0 <= figures["fall_rate"] <= 1 and figures["joint_mae_rad"] > 0 and figures["mpjpe_local_m"] > 0
        # every clip (200 control steps) scored up to the cap of 10 steps, or to its fall
        assert all(c["steps"] == 10 or (c["fell"] and c["steps"] < 10) for c in feed["per_clip"])
    assert "; scored on the first 10 control steps of each clip" in report
    reward = json.loads((entry.unit_dir("t1__latent__seed0__reward") / "metrics.json").read_text())["reward"]
    for row in reward["tasks"].values():
        assert 0.0 <= row["source"] <= 1.0 and 0.0 <= row["target"] <= 1.0
    assert len(reward["tasks"]) + len(reward["not_prompted"]) + len(reward["not_applicable"]) == 41
    assert reward["not_applicable"] == []  # T1 has arm tips and knees: every task applies


def test_each_causal_encoder_variant_drives_the_latent_tracker_in_closed_loop(evaluated):
    entry = evaluated.entry("evaluate")
    variant_units = sorted(n for n in entry.unit_names if "__variant__" in n)
    # loro__g1 on its held-out robot only; bidirectional not rolled out; joint trackers take no latent
    assert variant_units == [
        "g1__latent__seed0__variant__fraction__0.5",
        "g1__latent__seed0__variant__loro__g1",
        "t1__latent__seed0__variant__fraction__0.5",
        "t1__latent__seed0__variant__loro__t1",
    ]
    tracking = json.loads((entry.unit_dir("g1__latent__seed0__tracking") / "metrics.json").read_text())
    report = entry.file("report.md").read_text()
    section = report[report.index("## Encoder variants, closed-loop tracking (validation clips)") :]
    section = section[: section.index("## Encoder variants, closed-loop tracking (train clips)")]
    assert "8 envs x 2 iterations = 384 env steps, cpu (smoke budget" in section
    assert "| g1 | bidirectional |" in section and "not applicable (not causal)" in section
    random, oracle = (tracking["feeds"][f]["validation"]["joint_mae_rad"] for f in ("random_held", "oracle"))
    with np.load(entry.unit_dir("g1__latent__seed0__tracking") / "rollout.npz") as unified:
        unified_qpos = unified["qpos_encoder"]
    for name, trained_on in (("loro__g1", ["t1"]), ("fraction__0.5", ["g1", "t1"])):
        unit = entry.unit_dir(f"g1__latent__seed0__variant__{name}")
        metrics = json.loads((unit / "metrics.json").read_text())
        assert metrics["encoder_variant"]["name"] == name and metrics["encoder_variant"]["train_robots"] == trained_on
        assert set(metrics["feeds"]) == {"encoder"}
        figures = metrics["feeds"]["encoder"]["validation"]
        assert figures["clips"] == 2 and figures["steps"] > 0 and figures["joint_mae_rad"] > 0
        # the policy saw this variant's ẑ, not the unified encoder's: it moved differently
        with np.load(unit / "rollout.npz") as executed:
            qpos = executed["qpos_encoder"]
        assert qpos.shape == unified_qpos.shape and not np.allclose(qpos, unified_qpos, equal_nan=True)
        closed = (random - figures["joint_mae_rad"]) / (random - oracle)
        row = next(line for line in section.splitlines() if line.startswith(f"| g1 | {name} |"))
        assert f"| {closed:.4f} |" in row and f"| {figures['joint_mae_rad']:.4f} |" in row
    assert "g1__loro__g1" in entry.metrics["variant_gap_closed"]


def test_probe_decodes_more_pose_from_z_star_than_from_random_latents(evaluated):
    for robot in ("g1", "t1"):
        probe = json.loads((evaluated.entry("evaluate").unit_dir(f"{robot}__probe") / "metrics.json").read_text())[
            "probe"
        ]
        assert probe["oracle"]["joint_mae_rad"] < probe["random"]["joint_mae_rad"]
        assert probe["oracle"]["key_body_mae_m"] < probe["random"]["key_body_mae_m"]


def test_a_tracker_from_another_robot_is_refused_naming_both(evaluated):
    tracker = evaluated.entry("tracker")
    evaluate = evaluated.entry("evaluate")
    g1_policy = tracker.unit_dir("g1__latent__seed0") / "policy.pt"
    t1_corpus = evaluate.unit_dir("t1__latent__seed0__tracking") / "reference.npz"
    with pytest.raises(InputError, match=r"trained for robot 'g1'.*not for robot 't1'"):
        TrackerRollout(compile_robot("t1"), g1_policy, t1_corpus)


def test_goal_reaching_scores_each_goal_from_standing(evaluated):
    from crossbfm.datasets.robot_motion import read_robot_motion
    from crossbfm.stages.encoder import read_split

    retarget = evaluated.entry("retarget")
    _, validation, _ = read_split(evaluated.entry("ingest").file("catalog.json"))
    for robot_name in ("g1", "t1"):
        unit = evaluated.entry("evaluate").unit_dir(f"{robot_name}__latent__seed0__goal")
        goal = json.loads((unit / "metrics.json").read_text())["goal"]
        schedule = (goal["num_goals"], goal["goal_steps"], goal["transition_steps"], goal["window_steps"])
        assert schedule == (2, 12, 4, 5)
        assert set(goal["feeds"]) == {"encoder", "random"}
        goals = goal["feeds"]["encoder"]["goals"]
        assert [g["goal"] for g in goals] == [0, 1]
        assert {g["clip"] for g in goals} <= set(validation)
        robot = compile_robot(robot_name)
        standing = robot.standing_qpos[robot.joint_qpos_adr]
        poses = []
        for g in goals:
            assert g["frame"] >= 63  # a full 64-frame encoder window ends at the goal pose
            motion = read_robot_motion(retarget.unit_dir(f"{g['clip']}__{robot_name}") / "motion.mcap")
            poses.append(motion.joint_pos_rad[g["frame"]])
        assert goal["standing_joint_mae_rad"] == pytest.approx(np.abs(np.array(poses) - standing).mean(), rel=1e-9)
        for feed in goal["feeds"].values():
            assert 0 <= feed["fall_rate"] <= 1 and feed["falls"] == round(feed["fall_rate"])
            scored = [g["joint_mae_rad"] for g in feed["goals"] if g["joint_mae_rad"] == g["joint_mae_rad"]]
            assert len(scored) == feed["scored_goals"] and all(0 < e < 3 for e in scored)
            assert feed["joint_mae_rad"] == (pytest.approx(np.mean(scored)) if scored else None)
            peaks = [t["peak_joint_acc_rad_s2"] for t in feed["transitions"]]
            assert len(peaks) == 1 and all(p != p or p > 0 for p in peaks)  # NaN: fell before the switch ended
            if feed["falls"] == 0:  # a robot still up at the end was scored on every goal
                assert feed["scored_goals"] == 2 and peaks[0] == peaks[0]
        # from standing, even a smoke tracker stands through the first goal's 12 steps (0.24 s)
        assert goal["feeds"]["encoder"]["scored_goals"] >= 1


def test_view_shows_each_rollout_beside_its_reference(evaluated, tmp_path):
    import mujoco
    from test_viewer import _column, _read_rrd
    from typer.testing import CliRunner

    from crossbfm.pipeline.cli import app
    from crossbfm.stages.encoder import read_split
    from crossbfm.viewer.data import load_rollouts

    clip = read_split(evaluated.entry("ingest").file("catalog.json"))[1][0]  # a validation clip
    out = tmp_path / "rollout.rrd"
    sets = [arg for key, value in EVALUATE.items() for arg in ("--set", f"{key}={json.dumps(value)}")]  # TOML values
    result = CliRunner().invoke(
        app,
        [
            "view",
            "--clip",
            clip,
            "-r",
            "t1",
            "--rollout",
            "encoder",
            "--save",
            str(out),
            "-w",
            str(evaluated.workspace),
            *sets,
        ],
    )
    assert result.exit_code == 0, result.output
    assert "t1__latent__seed0__encoder" in result.output and "t1__joint__seed0__reference" in result.output
    chunks = _read_rrd(out)
    for name in ("t1__latent__seed0__encoder", "t1__joint__seed0__reference"):
        assert any(e.startswith(f"/world/{name}/") for e in chunks) and f"/rollout_joint_error/{name}" in chunks
    assert any(e.startswith("/world/t1/") for e in chunks) and not any(e.startswith("/world/g1") for e in chunks)
    # the rollout's bodies are MuJoCo FK of the qpos the evaluate stage recorded, on the clip's timeline
    batches = chunks["/world/t1__latent__seed0__encoder/Trunk"]
    times = np.concatenate([b.column("time").cast("int64").to_numpy() for b in batches if "time" in b.schema.names])
    frames = _column(batches, "frame").astype(np.int64)
    translations = np.array(_column(batches, "Transform3D:translation").tolist(), dtype=np.float64).reshape(-1, 3)
    steps = len(times)  # up to the clip's end or the fall
    unit = evaluated.entry("evaluate").unit_dir("t1__latent__seed0__tracking")
    with np.load(unit / "reference.npz") as reference, np.load(unit / "rollout.npz") as executed:
        row = 1 + int(reference["clip_start"][list(reference["clip_names"]).index(clip)])  # frame 1: the first scored
        qpos = executed["qpos_encoder"][row : row + steps].astype(np.float64)
        joint_ref = reference["joint_pos"][row : row + steps]
    assert steps > 0 and np.isfinite(qpos).all()
    robot = compile_robot("t1")
    data = mujoco.MjData(robot.model)
    for step in sorted({0, steps // 2, steps - 1}):
        frame = step + 1  # scored against reference frame step + 1, at (step + 1) / 50 s
        index = int(np.argmin(np.abs(times - frame * 20_000_000)))
        assert abs(times[index] - frame * 20_000_000) < 1000
        assert frames[index] == frame * 30 // 50
        data.qpos[:] = qpos[step]
        mujoco.mj_kinematics(robot.model, data)
        np.testing.assert_allclose(translations[index], data.xpos[robot.model.body("Trunk").id], atol=1e-5)
    errors = np.array(
        _column(chunks["/rollout_joint_error/t1__latent__seed0__encoder"], "Scalars:scalars").tolist()
    ).reshape(-1)
    np.testing.assert_allclose(errors, np.abs(qpos[:, 7:] - joint_ref).mean(axis=1), atol=1e-6)
    # a rollout that ended at the step cap did not fall: the flag is the evaluate unit's own
    per_clip = json.loads((unit / "metrics.json").read_text())["feeds"]["encoder"]["per_clip"]
    rollout = load_rollouts(evaluated, clip, ["t1"], "encoder")["t1__latent__seed0__encoder"]
    assert rollout.fell == next(r["fell"] for r in per_clip if r["clip"] == clip)
