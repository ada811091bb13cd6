"""Retargeting on real LAFAN1 clips: quality, backends, ground, failures, the MCAP output, the stage."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import mujoco
import numpy as np
import pytest

from crossbfm.datasets.bvh import load_bvh
from crossbfm.datasets.robot_motion import read_robot_motion, write_robot_motion
from crossbfm.errors import ConfigError, InputError
from crossbfm.retarget.base import IKSettings
from crossbfm.retarget.compare import joint_mae_rad, read_reference_csv
from crossbfm.retarget.ground import GroundSettings, analyse_human_ground
from crossbfm.retarget.retargeter import retarget_clip
from crossbfm.retarget.slip import NEAR_FLOOR_M, lowest_material_points_w
from crossbfm.retarget.stance import sole_front_point_b, swing_lift_m
from crossbfm.retarget.targets import (
    TargetSettings,
    build_ik_targets,
    compute_scales,
    robot_ik_points_w,
    scaled_joint_positions_w,
)
from crossbfm.robots import compile_robot
from crossbfm.robots.resolve import ROBOT_PATH_ENV

FRAMES = 300


@pytest.fixture
def robot_path(shared: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """``$CROSSBFM_ROBOT_PATH`` pointing at ../shared/menagerie (holds the Fourier N1)."""
    monkeypatch.setenv(ROBOT_PATH_ENV, str(shared / "menagerie"))
    return shared / "menagerie"


@pytest.fixture(scope="module")
def g1():
    return compile_robot("g1")


@pytest.fixture(scope="module")
def walk(lafan_dir: Path):
    return load_bvh(lafan_dir / "walk4_subject1.bvh").slice_frames(0, FRAMES)


@pytest.fixture(scope="module")
def walk_g1(walk, g1):
    return retarget_clip(walk, g1, backend="mink")


def test_g1_walk_quality(walk_g1, walk):
    m = walk_g1.metrics
    assert m["frames"] == FRAMES
    assert m["key_body_error_mean_m"] < 0.05 and m["key_body_error_max_m"] < 0.25
    assert m["key_body_error_foot_mean_m"] < 0.03
    assert m["joint_limit_violations"] == 0
    assert m["lowest_point_m"] >= -0.01 and m["penetration_frames_share"] == 0.0
    assert m["floating_frames_share"] <= 0.01
    assert m["foot_skating_m_s"] < 0.1
    assert 0.0 < m["foot_slip_contact_point_m_s"] <= 2.0 * m["human_toe_slip_m_s"]
    assert 0.0 < m["foot_slip_body_origin_m_s"] < 0.1
    assert 1.0 <= m["ik_iterations_mean"] <= 4.0
    assert 0.6 < m["scale_leg"] < 0.85  # G1 legs are ~0.62 m, the subject's ~0.86 m
    motion = walk_g1.motion
    np.testing.assert_array_equal(motion.timestamps_s, walk.timestamps_s)
    # the motion moves with the human: the root travels as far as the scaled human root
    human_travel = np.linalg.norm(walk.root_pos_w[-1, :2] - walk.root_pos_w[0, :2]) * m["scale_leg"]
    robot_travel = np.linalg.norm(motion.root_pos_w[-1, :2] - motion.root_pos_w[0, :2])
    assert abs(robot_travel - human_travel) < 0.1
    # qvel is the finite difference of qpos
    dt = 1.0 / walk.fps
    np.testing.assert_allclose(motion.qvel[1:-1, 6:], (motion.qpos[2:, 7:] - motion.qpos[:-2, 7:]) / (2 * dt), atol=1e-9)


def test_placo_solves_the_same_task(walk, g1, walk_g1):
    placo_result = retarget_clip(walk, g1, backend="placo")
    assert placo_result.metrics["joint_limit_violations"] == 0
    assert np.mean(np.abs(placo_result.motion.joint_pos_rad - walk_g1.motion.joint_pos_rad)) < 0.01
    assert abs(placo_result.metrics["key_body_error_mean_m"] - walk_g1.metrics["key_body_error_mean_m"]) < 0.01


def test_joint_mae_against_the_reference_retargeter(lafan_dir, shared, g1):
    human = load_bvh(lafan_dir / "dance1_subject1.bvh").slice_frames(0, FRAMES)
    result = retarget_clip(human, g1)
    reference = read_reference_csv(shared / "data" / "g1_reference" / "dance1_subject1.csv", g1.model.nq)
    mae = joint_mae_rad(result.motion.joint_pos_rad, reference[:, 7:])
    assert mae < 0.3  # different retargeters differ (~0.2 rad); an unrelated motion gives > 0.4
    shuffled = joint_mae_rad(result.motion.joint_pos_rad, reference[::-1, 7:][:FRAMES])
    assert shuffled > mae + 0.05
    # the hand frames bring the wrists towards the other retargeter's
    pairs = tuple(
        dataclasses.replace(p, orientation_weight=0.0) if p.human in ("LeftHand", "RightHand") else p
        for p in g1.config.ik_pairs
    )
    without_hands = retarget_clip(human, compile_robot(dataclasses.replace(g1.config, ik_pairs=pairs)))
    wrists = [i for i, name in enumerate(g1.joint_names) if "wrist" in name]
    def wrist_mae(motion):
        return joint_mae_rad(motion.joint_pos_rad[:, wrists], reference[:, 7:][:, wrists])
    assert wrist_mae(result.motion) < wrist_mae(without_hands.motion) - 0.08
    assert mae < joint_mae_rad(without_hands.motion.joint_pos_rad, reference[:, 7:])


def test_hand_orientation_needs_wrist_joints(walk):
    t1 = compile_robot("t1")  # T1's hand link is its forearm: no wrist
    pairs = tuple(
        dataclasses.replace(p, orientation_weight=0.3) if p.human == "LeftHand" else p for p in t1.config.ik_pairs
    )
    robot = compile_robot(dataclasses.replace(t1.config, ik_pairs=pairs))
    with pytest.raises(ConfigError, match=r"robot 't1'.*LeftHand has an orientation_weight.*no wrist"):
        retarget_clip(walk.slice_frames(0, 10), robot)


def test_per_bone_scales_give_the_robot_its_limb_segments(walk, g1):
    per_bone, per_limb = compute_scales(walk, g1), compute_scales(walk, g1, "per_limb")
    assert per_limb.upper_arm == per_limb.forearm == per_limb.arm and per_limb.thigh == per_limb.shin == per_limb.leg
    robot_points = robot_ik_points_w(g1, g1.standing_qpos)
    names = walk.skeleton.joint_names

    def segment_m(points, a, b):
        return np.mean([
            np.median(np.linalg.norm(points[:, names.index(f"{s}{b}")] - points[:, names.index(f"{s}{a}")], axis=-1))
            for s in ("Left", "Right")
        ])

    misses = []
    for a, b in (("Arm", "ForeArm"), ("ForeArm", "Hand"), ("UpLeg", "Leg"), ("Leg", "Foot")):
        robot_m = np.mean([np.linalg.norm(robot_points[f"{s}{b}"] - robot_points[f"{s}{a}"]) for s in ("Left", "Right")])
        assert segment_m(scaled_joint_positions_w(walk, per_bone), a, b) == pytest.approx(robot_m, abs=0.002)
        misses.append(abs(segment_m(scaled_joint_positions_w(walk, per_limb), a, b) - robot_m))
    assert max(misses) > 0.01  # G1's upper arm / forearm ratio is not a human's


def test_per_bone_scales_cut_the_elbow_error(walk, g1, walk_g1):
    per_limb = retarget_clip(walk, g1, targets=TargetSettings(bone_scales="per_limb")).metrics
    assert walk_g1.metrics["key_body_error_elbow_mean_m"] < 0.7 * per_limb["key_body_error_elbow_mean_m"]


def _contact_runs(contact: np.ndarray) -> list[np.ndarray]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], contact.astype(int), [0]])))
    return [np.arange(a, b) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def test_stance_lock_holds_the_contact_point_and_yaw_and_releases_smoothly(walk, g1):
    ground = analyse_human_ground(walk, GroundSettings())
    locked = build_ik_targets(walk, g1, ground)
    free = build_ik_targets(walk, g1, ground, TargetSettings(stance_foot_lock=False))
    humans = [p.human for p in g1.config.ik_pairs]
    forward_b = np.array([1.0, 0.0, 0.0])  # G1's feet face +x in the standing pose
    for side, name in enumerate(("LeftFoot", "RightFoot")):
        k = humans.index(name)
        contact_b = sole_front_point_b(g1, int(g1.ik_body_ids[k])) - g1.ik_offsets_m[k]

        def point_xy(targets, k=k, contact_b=contact_b):
            return (targets.pos_w[:, k] + np.einsum("tij,j->ti", targets.rot_w[:, k], contact_b))[:, :2]

        def yaw(targets, k=k):
            forward = np.einsum("tij,j->ti", targets.rot_w[:, k], forward_b)
            return np.arctan2(forward[:, 1], forward[:, 0])

        runs = [r for r in _contact_runs(ground.foot_contact[:, side]) if len(r) > 3]
        assert len(runs) >= 3
        for run in runs:
            assert np.ptp(point_xy(locked)[run], axis=0).max() < 1e-9
            assert np.ptp(yaw(locked)[run]) < 1e-9
        assert max(np.ptp(point_xy(free)[run], axis=0).max() for run in runs) > 0.005  # the human foot rolls
        # no jump at touchdown or lift-off: per-frame steps stay those of the free targets, plus a fade
        step = np.linalg.norm(np.diff(locked.pos_w[:, k, :2], axis=0), axis=1)
        free_step = np.linalg.norm(np.diff(free.pos_w[:, k, :2], axis=0), axis=1)
        assert step.max() < free_step.max() + 0.01
        outside = ~ground.foot_contact[:, side]
        assert np.allclose(locked.pos_w[outside, k], free.pos_w[outside, k], atol=0.05)


def _forward_kinematics(robot, qpos: np.ndarray):
    """Per-frame ``geom_xpos``, ``geom_xmat``, ``xpos``, ``xmat`` of a robot motion."""
    data = mujoco.MjData(robot.model)
    out = []
    for q in qpos:
        data.qpos[:] = q
        mujoco.mj_kinematics(robot.model, data)
        out.append((data.geom_xpos.copy(), data.geom_xmat.copy(), data.xpos.copy(), data.xmat.copy()))
    return [np.stack(a) for a in zip(*out, strict=True)]


def test_the_robot_sole_stays_put_in_stance_and_leaves_without_a_jump(walk, g1, walk_g1):
    """On the robot's motion (not its targets): while a human foot is planted, the robot sole's
    front point stays within 1 cm; the first steps after lift-off move it as far as the human toe
    moves (1 cm slack), so the released lock does not jump."""
    ground = analyse_human_ground(walk, GroundSettings())
    _, _, xpos, xmat = _forward_kinematics(g1, walk_g1.motion.qpos)
    leg = walk_g1.metrics["scale_leg"]
    for side, (foot, toe) in enumerate((("LeftFoot", "LeftToe"), ("RightFoot", "RightToe"))):
        body = int(g1.ik_body_ids[[p.human for p in g1.config.ik_pairs].index(foot)])
        front_w = xpos[:, body] + np.einsum("tij,j->ti", xmat[:, body].reshape(-1, 3, 3), sole_front_point_b(g1, body))
        toe_w = leg * walk.joint_pos_w[:, walk.skeleton.index(toe)]
        runs = [r for r in _contact_runs(ground.foot_contact[:, side]) if len(r) > 3]
        assert len(runs) >= 3
        lift_offs = 0
        for run in runs:
            assert np.ptp(front_w[run, :2], axis=0).max() < 0.01
            after = np.arange(run[-1], run[-1] + 5)
            if after[-1] < walk.num_frames:
                robot_step = np.linalg.norm(np.diff(front_w[after, :2], axis=0), axis=1)
                toe_step = np.linalg.norm(np.diff(toe_w[after, :2], axis=0), axis=1)
                assert np.all(robot_step < toe_step + 0.01)
                lift_offs += 1
        assert lift_offs >= 2


def test_swing_lift_rises_smoothly_from_each_contact():
    contact = np.zeros((20, 2), dtype=bool)
    contact[:5, 0] = contact[15:, 0] = True  # left: a 10-frame swing; right: never down
    lift = swing_lift_m(contact, 0.03, 4)
    assert np.all(lift[contact[:, 0], 0] == 0.0)
    assert np.allclose(lift[8:12, 0], 0.03) and np.allclose(lift[:, 1], 0.03)
    assert np.abs(np.diff(lift[:, 0])).max() <= 1.5 * 0.03 / 4 + 1e-12  # smoothstep's steepest slope
    assert lift[5, 0] < 0.2 * 0.03 and lift[14, 0] < 0.2 * 0.03  # slow at lift-off and touchdown


def test_swing_feet_clear_the_floor_band_between_contacts(lafan_dir, g1):
    """dance1 has the foot skimming the floor between the human's contacts: away from any contact
    the robot's foot stays above the slip metric's band, and contact-point slip is within 2x the
    human toe's, with the ground targets kept."""
    dance = load_bvh(lafan_dir / "dance1_subject1.bvh").slice_frames(0, FRAMES)
    result = retarget_clip(dance, g1)
    settings = TargetSettings()
    ground = analyse_human_ground(dance, GroundSettings())
    swing = swing_lift_m(ground.foot_contact, settings.swing_clearance_m, round(settings.swing_ramp_s * dance.fps))
    geom_xpos, geom_xmat, _, _ = _forward_kinematics(g1, result.motion.qpos)
    for side, foot in enumerate(("LeftFoot", "RightFoot")):
        body = int(g1.ik_body_ids[[p.human for p in g1.config.ik_pairs].index(foot)])
        lowest_z = lowest_material_points_w(g1.collision, geom_xpos, geom_xmat, body)[0][:, 2]
        away = swing[:, side] == settings.swing_clearance_m
        assert away.sum() >= 10
        assert lowest_z[away].min() > NEAR_FLOOR_M
    m = result.metrics
    assert m["foot_slip_contact_point_m_s"] <= 2.0 * m["human_toe_slip_m_s"]
    assert m["lowest_point_m"] >= -0.01 and m["floating_frames_share"] <= 0.01 and m["joint_limit_violations"] == 0


def test_foot_targets_cut_the_slip(walk, g1, walk_g1):
    bare = retarget_clip(walk, g1, targets=TargetSettings(foot_clearance=False, stance_foot_lock=False)).metrics
    m = walk_g1.metrics
    assert m["foot_slip_contact_point_m_s"] < 0.9 * bare["foot_slip_contact_point_m_s"]
    assert m["lowest_point_m"] >= -0.01 and m["floating_frames_share"] <= 0.01


def test_self_collision_avoidance_removes_self_contacts(walk):
    t1 = compile_robot("t1")  # its hands brush the trunk on this walk
    free = retarget_clip(walk, t1).metrics
    avoiding = retarget_clip(walk, t1, settings=IKSettings(self_collision=True)).metrics
    assert free["self_contacts_per_frame"] > 0.2
    assert avoiding["self_contacts_per_frame"] < 0.25 * free["self_contacts_per_frame"]
    assert avoiding["joint_limit_violations"] == 0 and avoiding["key_body_error_mean_m"] < 0.05
    with pytest.raises(ConfigError, match="mink-backend option"):
        retarget_clip(walk.slice_frames(0, 5), t1, backend="placo", settings=IKSettings(self_collision=True))


def test_scale_comes_from_limb_lengths(walk, g1):
    scales = compute_scales(walk, g1)
    bigger = dataclasses.replace(walk, joint_pos_w=2.0 * walk.joint_pos_w)
    doubled = compute_scales(bigger, g1)
    assert doubled.leg == pytest.approx(scales.leg / 2) and doubled.arm == pytest.approx(scales.arm / 2)
    t1 = compute_scales(walk, compile_robot("t1"))
    assert t1.leg < scales.leg  # T1's legs are shorter than G1's
    # the scaled skeleton has the robot's hip width, and shoulders at least as wide as the robot's
    robot_points = robot_ik_points_w(g1, g1.standing_qpos)
    scaled = scaled_joint_positions_w(walk, scales)
    names = walk.skeleton.joint_names

    def width(points, left, right):
        return np.median(np.linalg.norm(points[..., names.index(left), :] - points[..., names.index(right), :], axis=-1))

    robot_width = {k: np.linalg.norm(robot_points[k[0]] - robot_points[k[1]]) for k in (("LeftUpLeg", "RightUpLeg"), ("LeftArm", "RightArm"))}
    assert scales.hip_width > scales.torso  # G1's hips are wide for its torso
    assert width(scaled, "LeftUpLeg", "RightUpLeg") == pytest.approx(robot_width["LeftUpLeg", "RightUpLeg"], abs=0.01)
    assert width(scaled, "LeftArm", "RightArm") >= robot_width["LeftArm", "RightArm"] - 0.01


def test_ground_on_a_floor_phase(lafan_dir, g1):
    human = load_bvh(lafan_dir / "fallAndGetUp1_subject1.bvh")
    low = np.min(human.joint_pos_w[:, 0, 2])
    lowest_frame = int(np.argmin(human.joint_pos_w[:, 0, 2]))
    window = human.slice_frames(max(0, lowest_frame - 150), lowest_frame + 150)
    assert low < 0.4  # the window really has the body near the floor
    m = retarget_clip(window, g1).metrics
    assert m["lowest_point_m"] >= -0.01
    assert m["floating_frames_share"] <= 0.01
    assert m["joint_limit_violations"] == 0


def test_bad_human_frame_names_clip_frame_and_joint(walk, g1):
    pos = walk.joint_pos_w.copy()
    pos[40:, 3] = np.nan  # left ankle lost from frame 40 on
    broken = dataclasses.replace(walk.slice_frames(0, 60), joint_pos_w=pos[:60])
    with pytest.raises(InputError, match=r"clip 'walk4_subject1' robot 'g1'.*frame 40 \(joint 'LeftFoot'\)"):
        retarget_clip(broken, g1)


def test_ik_failure_names_clip_and_frame(walk, g1, monkeypatch):
    from crossbfm.errors import CrossBFMError
    from crossbfm.retarget.mink_backend import MinkBackend

    solve = MinkBackend.solve
    calls = []

    def failing_solve(self, pos_w, rot_w):
        calls.append(1)
        if len(calls) == 26:
            raise CrossBFMError("IK QP has no solution")
        return solve(self, pos_w, rot_w)

    monkeypatch.setattr(MinkBackend, "solve", failing_solve)
    with pytest.raises(InputError, match=r"clip 'walk4_subject1' robot 'g1': IK failed at frame 25: IK QP has no solution"):
        retarget_clip(walk.slice_frames(0, 40), g1)


def test_motion_mcap_round_trip_is_deterministic(walk, g1, walk_g1, tmp_path):
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_robot_motion(first, walk_g1.motion)
    write_robot_motion(second, retarget_clip(walk, g1).motion)  # a second, independent solve
    assert first.read_bytes() == second.read_bytes()
    back = read_robot_motion(first)
    np.testing.assert_array_equal(back.qpos, walk_g1.motion.qpos)
    np.testing.assert_array_equal(back.qvel, walk_g1.motion.qvel)
    np.testing.assert_array_equal(back.key_body_pos_w, walk_g1.motion.key_body_pos_w)
    assert back.joint_names == walk_g1.motion.joint_names and back.robot == "g1"
    part = read_robot_motion(first, start_s=2.0, end_s=3.0)
    assert part.start_frame == 60 and part.num_frames == 30


def test_stage_runs_every_clip_on_every_robot(tmp_path, shared, monkeypatch):
    import crossbfm.pipeline as pipeline
    monkeypatch.setenv(ROBOT_PATH_ENV, str(shared / "menagerie"))
    overrides = {"ingest.duration_s": 6.0, "ingest.clips_per_behaviour": 1, "retarget.robots": ["g1", "n1"]}
    report = pipeline.run(until="retarget", workspace=tmp_path, overrides=overrides, jobs=1)
    stage = report.stages["retarget"]
    clips = report.stages["ingest"]["metrics"]["clips"]
    assert stage["units_built"] == 2 * clips
    summary = stage["metrics"]["robots"]
    assert set(summary) == {"g1", "n1"} and stage["metrics"]["robots_left_out"] == {}
    for robot in ("g1", "n1"):
        assert summary[robot]["joint_limit_violations"] == 0
        assert summary[robot]["lowest_point_m"] >= -0.01
    again = pipeline.run(until="retarget", workspace=tmp_path, overrides=overrides, jobs=1)
    assert again.stages["retarget"]["status"] == "cached"
    entry = pipeline.open_pipeline(tmp_path, overrides=overrides).entry("retarget")
    ingest = pipeline.open_pipeline(tmp_path, overrides=overrides).entry("ingest")
    clip = ingest.unit_names[-1]
    motion = read_robot_motion(entry.unit_dir(f"{clip}__n1") / "motion.mcap")
    human_frames = entry.unit(f"{clip}__n1")["metrics"]["frames"]
    assert motion.robot == "n1" and motion.num_frames == human_frames
    # without the N1 folder the default robot set still runs, and says why N1 is left out
    # (a fresh workspace: the engine's stage key does not see robot resolution, see the report)
    monkeypatch.delenv(ROBOT_PATH_ENV)
    report = pipeline.run(until="retarget", workspace=tmp_path / "without_n1", overrides=overrides, jobs=1)
    assert "fourier_n1/n1.xml not found" in report.stages["retarget"]["metrics"]["robots_left_out"]["n1"]


NOT_COMPARABLE = {("berkeley_humanoid", s) for s in ("left_hip_roll", "right_hip_roll", "left_hip_yaw", "right_hip_yaw")} | {
    ("op3", f"{side}_{joint}") for side in ("left", "right") for joint in ("elbow", "shoulder_pitch", "shoulder_roll")
}
"""Berkeley's hip axes are canted 45 degrees between roll and yaw, and OP3's elbow turns about
the forward axis (a T-pose design): these joints have no single-slot G1 counterpart. OP3's
shoulder has no yaw joint: with the arm along the pitch axis (sideways) it is at a gimbal point,
and the IK leaves it on either branch (pitch and roll both turned by about pi, the elbow bent the
other way, the same elbow and hand positions), decided by millimetres of target: on this dance
excerpt the right arm takes the other branch from frame ~110 with per-bone scales and the foot
targets on."""


def test_slot_signs_agree_with_g1_on_the_same_clip(lafan_dir, g1, robot_path):
    """Every robot's slot trajectories move with G1's (a wrong sign or offset correlates negatively)."""
    from crossbfm.align.features import slot_angles
    from crossbfm.robots import JOINT_SLOTS

    def slots_of(robot, human):
        motion = retarget_clip(human, robot).motion
        angles, present = slot_angles(motion.joint_pos_rad, motion.joint_names, robot.config.joint_slots)
        return angles, present.astype(bool)

    human = load_bvh(lafan_dir / "dance1_subject1.bvh").slice_frames(0, FRAMES)
    reference, _ = slots_of(g1, human)
    for name in ("t1", "h1", "n1", "op3", "berkeley_humanoid", "apollo"):
        slots, present = slots_of(compile_robot(name), human)
        correlations = []
        for i, slot in enumerate(JOINT_SLOTS):
            a, b = reference[:, i], slots[:, i]
            if not present[i] or (name, slot) in NOT_COMPARABLE or a.std() < 0.1 or b.std() < 0.05:
                continue
            correlation = np.corrcoef(a, b)[0, 1]
            assert correlation > 0.0, (name, slot, correlation)
            correlations.append(correlation)
        assert len(correlations) >= 5 and np.median(correlations) > 0.8, (name, correlations)


@pytest.mark.slow
def test_robot_given_by_path_works_in_align_and_the_viewer(tmp_path):
    """retarget records a path-given config (source, sha256); align and view take it from there."""
    import json

    import crossbfm.pipeline as pipeline
    from crossbfm.robots.config import CONFIG_DIR
    from crossbfm.stages.retarget import ROBOT_CONFIGS_FILE, recorded_robot
    from crossbfm.viewer import load_view_clip

    config = tmp_path / "configs" / "my_g1.toml"
    config.parent.mkdir()
    config.write_text((CONFIG_DIR / "g1.toml").read_text().replace('name = "g1"', 'name = "my_g1"'))
    overrides = {
        "ingest.duration_s": 6.0, "ingest.clips_per_behaviour": 1, "ingest.clips": ("walk*",),
        "retarget.robots": [str(config)],
    }
    report = pipeline.run(until="align", workspace=tmp_path / "ws", overrides=overrides, jobs=1)
    assert report.stages["align"]["metrics"]["scale_m"].keys() == {"my_g1"}
    store = pipeline.open_pipeline(tmp_path / "ws", overrides=overrides)
    retarget = store.entry("retarget")
    record = json.loads(retarget.file(ROBOT_CONFIGS_FILE).read_text())["my_g1"]
    assert record["source"] == str(config.resolve()) and len(record["sha256"]) == 64
    view = load_view_clip(store)
    assert list(view.robots) == ["my_g1"] and view.robots["my_g1"].config.source == config.resolve()
    config.write_text(config.read_text() + "\n# edited after the run\n")
    with pytest.raises(ConfigError, match="my_g1.*changed since it was recorded"):
        recorded_robot(retarget, "my_g1")


def test_stage_refuses_self_collision_without_mink():
    from crossbfm.stages.retarget import RetargetParams, RetargetStage

    with pytest.raises(ConfigError, match="retarget.self_collision needs backend 'mink', got 'placo'"):
        RetargetStage()._robots(RetargetParams(robots=("g1",), backend="placo", self_collision=True))
    with pytest.raises(ConfigError, match="lock_release_s must be > 0"):
        RetargetStage()._robots(RetargetParams(robots=("g1",), lock_release_s=0.0))
    with pytest.raises(ConfigError, match="swing_clearance_m must be >= 0 m"):
        RetargetStage()._robots(RetargetParams(robots=("g1",), swing_clearance_m=-0.01))


def test_stage_parameters_default_to_the_library_settings_and_each_reaches_them():
    """The stage's flat parameters restate the settings' defaults (for ``--set retarget.X``): they
    must stay the same numbers, and every one of them must change the settings it is passed to."""
    import typing

    from crossbfm.stages.retarget import RetargetParams, _settings

    defaults = RetargetParams()
    settings = _settings(defaults)
    assert settings == (IKSettings(), GroundSettings(), TargetSettings())
    hints = typing.get_type_hints(RetargetParams)
    for field in dataclasses.fields(RetargetParams):
        if field.name in ("robots", "missing_robots", "backend"):  # what runs, not how
            continue
        value = getattr(defaults, field.name)
        if isinstance(value, bool):
            changed = not value
        elif isinstance(value, int | float):
            changed = value * 2 + 1
        else:
            changed = next(c for c in typing.get_args(hints[field.name]) if c != value)
        moved = _settings(dataclasses.replace(defaults, **{field.name: changed}))
        assert moved != settings, f"retarget.{field.name} does not reach the retargeter's settings"


def test_mink_backend_solves_the_qp_of_mink_solve_ik(walk, g1):
    """The backend's box-bounded daqp call gives mink.solve_ik's step with mink's joint and speed limits."""
    import mink

    from crossbfm.retarget.mink_backend import MinkBackend

    targets = build_ik_targets(walk, g1, analyse_human_ground(walk, GroundSettings()))
    settings = IKSettings()
    backend = MinkBackend(g1, settings, walk.dt_s)
    backend.reset(g1.standing_qpos)
    for t in range(12):  # away from the standing pose, joints near their limits on some frames
        backend.solve(targets.pos_w[t], targets.rot_w[t])
    backend.points.set_targets(targets.pos_w[12], targets.rot_w[12])
    speeds = {name: g1.config.max_joint_speed_rad_s for name in g1.joint_names}
    dt_s = walk.dt_s / settings.max_iterations
    for limits, speed_limited in (
        ([mink.ConfigurationLimit(g1.model), mink.VelocityLimit(g1.model, speeds)], True),
        ([mink.ConfigurationLimit(g1.model)], False),
    ):
        expected = mink.solve_ik(backend.configuration, backend.tasks, dt_s, "daqp", settings.damping, limits=limits)
        np.testing.assert_allclose(backend._velocity(dt_s, speed_limited), expected, rtol=0, atol=1e-8)


def test_stacked_point_task_jacobian_is_the_derivative_of_its_error(walk, g1):
    """Every row of the task's Jacobian (position rows from ``mj_jac``, rotation rows shared with
    the point's call or from ``mj_jacBody``) is the central difference of its error, at a pose off
    the standing one with the targets on that pose (where the rotation vector's derivative is the
    angular Jacobian)."""
    import mink

    from crossbfm.retarget.mink_backend import StackedPointTask

    task = StackedPointTask(g1)
    configuration = mink.Configuration(g1.model)
    rng = np.random.default_rng(0)
    qpos = g1.standing_qpos.copy()
    qpos[g1.joint_qpos_adr] += rng.uniform(-0.3, 0.3, len(g1.joint_qpos_adr))
    configuration.update(qpos)
    data = configuration.data
    pos_w = np.zeros((len(g1.config.ik_pairs), 3))
    rot_w = np.tile(np.eye(3), (len(g1.config.ik_pairs), 1, 1))
    pos_w[task.position_pairs] = task._points_w(data)
    rot_w[task.orientation_pairs] = data.xmat[task.orientation_bodies].reshape(-1, 3, 3)
    task.set_targets(pos_w, rot_w)
    np.testing.assert_allclose(task.compute_error(configuration), 0.0, atol=1e-12)
    jacobian = task.compute_jacobian(configuration)
    step = 1e-6
    numeric = np.empty_like(jacobian)
    for dof in range(g1.model.nv):
        errors = []
        for sign in (1.0, -1.0):
            moved = qpos.copy()
            mujoco.mj_integratePos(g1.model, moved, sign * step * np.eye(g1.model.nv)[dof], 1.0)
            configuration.update(moved)
            errors.append(task.compute_error(configuration))
        numeric[:, dof] = (errors[0] - errors[1]) / (2 * step)
    assert np.count_nonzero(np.abs(jacobian) > 1e-3) > jacobian.size // 8  # a tree: each row moves with its chain only
    np.testing.assert_allclose(jacobian, numeric, rtol=0, atol=1e-6)
