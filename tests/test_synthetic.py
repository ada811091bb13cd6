"""The embedded synthetic corpus, read back from the BVH files it writes: plausibility and variety."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from crossbfm.datasets.bvh import format_bvh, load_bvh
from crossbfm.datasets.human import HumanMotion
from crossbfm.datasets.synthetic import BEHAVIOURS, SyntheticCorpusConfig, generate_clip, write_corpus
from crossbfm.datasets.synthetic_rig import ANKLE_HEIGHT_M, TOE_HEIGHT_M

CONFIG = SyntheticCorpusConfig(duration_s=len(BEHAVIOURS) * 2 * 8.0, clips_per_behaviour=2, seed=0)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> dict[str, HumanMotion]:
    folder = tmp_path_factory.mktemp("synthetic")
    paths = write_corpus(CONFIG, folder)
    assert b"\r\n" in paths[0].read_bytes()  # LAFAN1-style file
    return {path.stem: load_bvh(path) for path in paths}


def _by_behaviour(corpus, behaviour):
    return [m for name, m in corpus.items() if name.startswith(behaviour)]


def test_names_and_sizes(corpus):
    assert len(BEHAVIOURS) >= 8
    assert sorted(corpus) == sorted(f"{b}{k}_subject{k}" for b in BEHAVIOURS for k in (1, 2))
    for motion in corpus.values():
        assert motion.fps == 30.0 and motion.num_frames == 240 and motion.skeleton.num_joints == 22


def test_default_corpus_is_at_least_ten_minutes(tmp_path: Path):
    default = SyntheticCorpusConfig()
    assert default.duration_s >= 600 and default.clips_per_behaviour >= 3
    paths = write_corpus(default, tmp_path)
    frames = sum(load_bvh(p).num_frames for p in paths)
    assert frames / 30.0 >= 600
    assert len(paths) == len(BEHAVIOURS) * default.clips_per_behaviour


def test_same_skeleton_as_lafan(corpus, lafan_dir: Path):
    real = load_bvh(lafan_dir / "dance1_subject2.bvh").skeleton
    synthetic = next(iter(corpus.values())).skeleton
    assert synthetic.joint_names == real.joint_names and synthetic.parents == real.parents
    assert np.allclose(synthetic.offsets_m[1:], real.offsets_m[1:], atol=1e-6)


def test_deterministic_by_seed():
    one = format_bvh(generate_clip("dance", 1, CONFIG))
    assert one == format_bvh(generate_clip("dance", 1, CONFIG))
    other = SyntheticCorpusConfig(duration_s=CONFIG.duration_s, clips_per_behaviour=2, seed=1)
    assert one != format_bvh(generate_clip("dance", 1, other))


def _feet(motion: HumanMotion):
    for side in ("Left", "Right"):
        ankle, _ = motion.joint(f"{side}Foot")
        toe, _ = motion.joint(f"{side}Toe")
        yield ankle, toe


def test_feet_planted_in_contact_and_no_ground_penetration(corpus):
    for name, motion in corpus.items():
        assert motion.joint_pos_w[..., 2].min() > -1e-4, name
        for ankle, toe in _feet(motion):
            contact = (ankle[:, 2] < ANKLE_HEIGHT_M + 0.005) & (toe[:, 2] < TOE_HEIGHT_M + 0.005)
            assert contact.mean() > 0.25, name  # every behaviour stands on the ground a good part of the time
            speed = np.linalg.norm(np.gradient(ankle[:, :2], motion.dt_s, axis=0), axis=-1)
            toe_speed = np.linalg.norm(np.gradient(toe[:, :2], motion.dt_s, axis=0), axis=-1)
            inner = contact & np.roll(contact, 1) & np.roll(contact, -1)  # both neighbours in contact too
            assert speed[inner].max() < 0.02 and toe_speed[inner].max() < 0.02, name


def _angle_deg(a, b):
    cos = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_joint_angles_within_human_ranges(corpus):
    for name, motion in corpus.items():
        p = {n: motion.joint(n)[0] for n in motion.skeleton.joint_names}
        left_w = p["LeftUpLeg"] - p["RightUpLeg"]
        for side in ("Left", "Right"):
            thigh, shank = p[f"{side}Leg"] - p[f"{side}UpLeg"], p[f"{side}Foot"] - p[f"{side}Leg"]
            knee = _angle_deg(thigh, shank)
            assert knee.max() < 160, name
            bent = knee > 10
            assert np.all(np.sum(np.cross(thigh, shank) * left_w, -1)[bent] > 0), name  # knees bend forward only
            elbow = _angle_deg(p[f"{side}ForeArm"] - p[f"{side}Arm"], p[f"{side}Hand"] - p[f"{side}ForeArm"])
            assert elbow.max() < 150, name
        spine, neck = p["Spine2"] - p["Hips"], p["Head"] - p["Neck"]
        assert _angle_deg(spine, neck).max() < 60, name
        assert _angle_deg(spine, np.array([0, 0, 1.0])).max() < 70, name  # never lies down


def test_smooth_bounded_jerk(corpus):
    for name, motion in corpus.items():
        jerk = np.linalg.norm(np.diff(motion.joint_pos_w, 3, axis=0), axis=-1) * motion.fps**3  # m/s^3
        assert np.percentile(jerk, 99) < 3000, name
        assert jerk.max() < 12000, name


def test_locomotion_travels_and_standing_does_not(corpus):
    def mean_speed(m):
        return np.linalg.norm(m.root_pos_w[-1, :2] - m.root_pos_w[0, :2]) / m.duration_s

    assert min(mean_speed(m) for m in _by_behaviour(corpus, "walk")) > 0.6
    assert min(mean_speed(m) for m in _by_behaviour(corpus, "run")) > 1.6
    for behaviour in ("idle", "wave", "crouch", "turn"):
        for m in _by_behaviour(corpus, behaviour):
            assert np.ptp(m.root_pos_w[:, :2], axis=0).max() < 0.15, m.clip
    crouch = _by_behaviour(corpus, "crouch")[0]
    assert crouch.root_pos_w[:, 2].min() < 0.6 < 0.85 < crouch.root_pos_w[:, 2].max()
    for m in _by_behaviour(corpus, "jump"):
        ankles_z = np.stack([a[:, 2] for a, _ in _feet(m)], -1)
        assert (ankles_z.min(axis=1) > ANKLE_HEIGHT_M + 0.05).any(), m.clip  # both feet off the ground


def _window_features(motion: HumanMotion, window: int = 60) -> np.ndarray:
    """Heading-invariant features of 2 s windows: (W, F)."""
    p = motion.joint_pos_w
    root = p[:, 0]
    left = p[:, motion.skeleton.index("LeftUpLeg")] - p[:, motion.skeleton.index("RightUpLeg")]
    yaw = np.unwrap(np.arctan2(left[:, 1], left[:, 0]))
    vel = np.gradient(root, motion.dt_s, axis=0)
    forward = np.stack([left[:, 1], -left[:, 0]], -1) / np.linalg.norm(left[:, :2], axis=-1, keepdims=True)
    v_forward = np.sum(vel[:, :2] * forward, -1)
    v_lateral = np.sum(vel[:, :2] * np.stack([-forward[:, 1], forward[:, 0]], -1), -1)
    hands = p[:, [motion.skeleton.index("LeftHand"), motion.skeleton.index("RightHand")], 2] - root[:, None, 2]
    ankles = p[:, [motion.skeleton.index("LeftFoot"), motion.skeleton.index("RightFoot")], 2]
    rows = []
    for s in range(0, motion.num_frames - window + 1, window):
        w = slice(s, s + window)
        rows.append(
            [
                root[w, 2].mean(),
                root[w, 2].std(),
                np.abs(v_forward[w]).mean(),
                np.abs(v_lateral[w]).mean(),
                np.abs(np.gradient(yaw[w], motion.dt_s)).mean(),
                hands[w].max(),
                hands[w].std(),
                ankles[w].std(),
                ankles[w].max(),
                np.abs(vel[w, 2]).mean(),
            ]
        )
    return np.array(rows)


def test_behaviours_are_distinct(corpus):
    """A nearest-centroid classifier on take 1 recognises the windows of take 2."""
    train = {b: _window_features(_by_behaviour(corpus, b)[0]) for b in BEHAVIOURS}
    test = {b: _window_features(_by_behaviour(corpus, b)[1]) for b in BEHAVIOURS}
    all_train = np.concatenate(list(train.values()))
    mean, std = all_train.mean(0), all_train.std(0) + 1e-9
    centroids = np.stack([((train[b] - mean) / std).mean(0) for b in BEHAVIOURS])
    correct = total = 0
    for k, b in enumerate(BEHAVIOURS):
        distance = np.linalg.norm(((test[b] - mean) / std)[:, None] - centroids[None], axis=-1)
        correct += int(np.sum(distance.argmin(1) == k))
        total += len(test[b])
    assert correct / total >= 0.85, f"accuracy {correct}/{total}"
