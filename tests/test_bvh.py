"""BVH reader: real LAFAN1 clips against an independent FK, channel orders, bad input, fuzzing."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crossbfm.datasets.bvh import YUP_TO_ZUP, bvh_to_motion, format_bvh, load_bvh, parse_bvh, read_bvh
from crossbfm.errors import InputError

REAL_CLIPS = ("walk4_subject1", "dance1_subject2", "fallAndGetUp1_subject1", "ground1_subject4")


# ---- an independent reference: plain Python text parsing and its own xyzw-free quaternion chain
def _q_axis(axis: str, deg: float) -> tuple[float, float, float, float]:
    half = math.radians(deg) / 2
    c, s = math.cos(half), math.sin(half)
    return {"X": (c, s, 0.0, 0.0), "Y": (c, 0.0, s, 0.0), "Z": (c, 0.0, 0.0, s)}[axis]


def _q_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _q_apply(q, v):
    w, x, y, z = q
    p = _q_mul(_q_mul(q, (0.0, *v)), (w, -x, -y, -z))
    return np.array(p[1:])


def _reference_poses(text: str, frames: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Y-up file-unit joint positions and global ``wxyz`` rotations of the given frames, from first principles."""
    lines = text.splitlines()
    joints, stack, i = [], [], 0
    while not lines[i].strip().startswith("MOTION"):
        words = lines[i].split()
        if words and words[0] in ("ROOT", "JOINT"):
            joints.append({"parent": stack[-1] if stack else -1, "channels": []})
            stack.append(len(joints) - 1)
        elif words and words[0] == "End":
            stack.append(None)
        elif words and words[0] == "OFFSET" and stack[-1] is not None:
            joints[stack[-1]]["offset"] = np.array([float(w) for w in words[1:4]])
        elif words and words[0] == "CHANNELS":
            joints[stack[-1]]["channels"] = words[2:]
        elif words and words[0] == "}":
            stack.pop()
        i += 1
    rows = [line for line in lines[i + 3 :] if line.strip()]
    out, out_rot = [], []
    for f in frames:
        values = [float(v) for v in rows[f].split()]
        pos, rot, k = [], [], 0
        for joint in joints:
            translation = joint["offset"].copy()
            q = (1.0, 0.0, 0.0, 0.0)
            for channel in joint["channels"]:
                if channel.endswith("position"):
                    translation["XYZ".index(channel[0])] = values[k]
                else:
                    q = _q_mul(q, _q_axis(channel[0], values[k]))
                k += 1
            if joint["parent"] < 0:
                pos.append(translation)
                rot.append(q)
            else:
                p = joint["parent"]
                pos.append(pos[p] + _q_apply(rot[p], translation))
                rot.append(_q_mul(rot[p], q))
        out.append(pos)
        out_rot.append(rot)
    return np.array(out), np.array(out_rot)


@pytest.fixture(scope="module", params=REAL_CLIPS)
def real_clip(request, lafan_dir: Path):
    path = lafan_dir / f"{request.param}.bvh"
    return path, load_bvh(path)


def test_real_clip_fk_matches_independent_chain(real_clip):
    """Every joint's world position and rotation agree with the plain-Python chain to float precision."""
    path, motion = real_clip
    frames = list(range(0, motion.num_frames, max(1, motion.num_frames // 40)))
    expected_yup_cm, expected_rot_yup = _reference_poses(path.read_text(), frames)
    expected_w = expected_yup_cm @ YUP_TO_ZUP.T * 0.01
    assert np.abs(motion.joint_pos_w[frames] - expected_w).max() < 1e-12  # metres, hips up to ~10 m away
    # Y-up -> Z-up conjugates a rotation by (x, y, z) -> (x, -z, y): the vector part maps the same way
    w, x, y, z = np.moveaxis(expected_rot_yup, -1, 0)
    expected_quat_w = np.stack([w, x, -z, y], axis=-1)
    assert np.abs(motion.joint_quat_w[frames] - expected_quat_w).max() < 1e-14


def test_real_clip_values_are_the_bits_of_loadtxt(real_clip):
    """The motion values are exactly the correctly rounded decimals (numpy's loadtxt / float())."""
    path, _ = real_clip
    raw = path.read_bytes()
    header_end = raw.index(b"\n", raw.index(b"Frame Time:")) + 1
    expected = np.loadtxt(io.BytesIO(raw[header_end:]), dtype=np.float64, comments=None, ndmin=2)
    assert parse_bvh(raw, path.name).values.tobytes() == expected.tobytes()  # -0.0 included


def test_motion_lines_any_whitespace_and_number_forms():
    """Blank lines, tabs, indentation, no final newline and every float() form parse as float() does."""
    numbers = ["0", "-0.000000", "+1.5", ".25", "7.", "1e-3", "-2.5E+2", "12345678901234567", "0.1"]
    rows = [numbers[:6] + numbers[6:] * 2, numbers[::-1] + numbers[:3]]
    text = "\n\t " + " \t ".join(rows[0]) + "  \r\n\r\n\n   " + "\t".join(rows[1])
    data = GOOD.replace(b"0 1 2 3 4 5 6 7 8 9 10 11\n0 1 2 3 4 5 6 7 8 9 10 11\n", text.encode())
    values = parse_bvh(data, "forms.bvh").values
    assert values.tobytes() == np.array([[float(v) for v in row] for row in rows]).tobytes()


def test_real_clip_geometry(real_clip):
    path, motion = real_clip
    assert motion.skeleton.num_joints == 22 and motion.fps == 30.0
    pos, parents = motion.joint_pos_w, np.array(motion.skeleton.parents)
    lengths = np.linalg.norm(pos[:, 1:] - pos[:, parents[1:]], axis=-1)  # (T, 21)
    assert np.abs(lengths - motion.skeleton.bone_lengths_m[1:]).max() < 1e-9
    assert np.allclose(np.linalg.norm(motion.joint_quat_w, axis=-1), 1.0)
    feet = [motion.skeleton.index(n) for n in ("LeftToe", "RightToe", "LeftFoot", "RightFoot")]
    lowest_foot_z = pos[:, feet, 2].min(axis=1)
    assert abs(np.percentile(lowest_foot_z, 5)) < 0.04  # the feet touch the ground...
    assert np.percentile(pos[..., 2].min(axis=1), 1) > -0.1  # ...and barely go through it
    if path.stem.startswith(("walk", "dance")):
        assert 0.8 < np.median(pos[:, 0, 2]) < 1.0  # standing hips
        head = motion.skeleton.index("Head")
        assert 1.5 < pos[:, head, 2].max() < 1.9  # Z is up: the head is up when standing
        assert np.median(pos[:, head, 2] - pos[:, 0, 2]) > 0.3


def test_crlf_and_lf_and_round_trip(lafan_dir: Path):
    raw = (lafan_dir / "walk4_subject1.bvh").read_bytes()
    assert b"\r\n" in raw
    crlf = parse_bvh(raw, "crlf")
    lf = parse_bvh(raw.replace(b"\r\n", b"\n"), "lf")
    assert np.array_equal(crlf.values, lf.values) and crlf.channels == lf.channels
    again = parse_bvh(format_bvh(crlf))
    assert np.array_equal(again.values, crlf.values)
    assert np.array_equal(again.offsets, crlf.offsets) and again.joint_names == crlf.joint_names


def _tiny_bvh(root_channels: str, child_channels: str, values: str) -> bytes:
    return (
        "HIERARCHY\nROOT Hips\n{\n  OFFSET 1 2 3\n  CHANNELS " + root_channels + "\n"
        "  JOINT Chest\n  {\n    OFFSET 0 10 0\n    CHANNELS " + child_channels + "\n"
        "    JOINT Head\n    {\n      OFFSET 0 5 1\n      CHANNELS 3 Yrotation Xrotation Zrotation\n"
        "      End Site\n      {\n        OFFSET 0 1 0\n      }\n    }\n  }\n}\n"
        "MOTION\nFrames: 2\nFrame Time: 0.02\n" + values
    ).encode()


@pytest.mark.parametrize(
    ("root", "child"),
    [
        ("6 Xposition Yposition Zposition Zrotation Yrotation Xrotation", "3 Zrotation Yrotation Xrotation"),
        ("6 Xrotation Zposition Yrotation Xposition Zrotation Yposition", "3 Xrotation Zrotation Yrotation"),
        (
            "6 Xposition Yposition Zposition Zrotation Yrotation Xrotation",
            "6 Xposition Yposition Zposition Yrotation Xrotation Zrotation",
        ),
        ("3 Xposition Yposition Zposition", "1 Zrotation"),
    ],
)
def test_any_channel_order_and_position_channels(root: str, child: str):
    rng = np.random.default_rng(0)
    count = int(root[0]) + int(child[0]) + 3
    rows = "\r\n".join(" ".join(f"{v:.4f}" for v in rng.uniform(-90, 90, count)) for _ in range(2)) + "\r\n"
    text = _tiny_bvh(root, child, rows)
    motion = bvh_to_motion(parse_bvh(text, "tiny.bvh"), "tiny", length_scale_m=1.0, up_axis="Z")
    expected, _ = _reference_poses(text.decode(), [0, 1])
    assert np.abs(motion.joint_pos_w - expected).max() < 1e-9
    assert motion.fps == 50.0


GOOD = _tiny_bvh(
    "6 Xposition Yposition Zposition Zrotation Yrotation Xrotation",
    "3 Zrotation Yrotation Xrotation",
    "0 1 2 3 4 5 6 7 8 9 10 11\n0 1 2 3 4 5 6 7 8 9 10 11\n",
)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (GOOD[:-30], r"bad\.bvh:\d+: .*(truncated|values)"),
        (
            GOOD.replace(b"0 1 2 3 4 5 6 7 8 9 10 11\n", b"0 1 2 3 4 5 6 7 8 9 10\n", 1),
            r"bad\.bvh:24: frame 0 has 11 values.*12 channels",
        ),
        (GOOD.replace(b"8 9 10 11\n", b"8 nan 10 11\n", 1), r"bad\.bvh:24: frame 0 value 9 is nan"),
        (GOOD.replace(b"8 9 10 11\n", b"8 inf 10 11\n", 1), r"bad\.bvh:24: frame 0 value 9 is inf"),
        (GOOD.replace(b"Frames: 2", b"Frames: 0"), r"bad\.bvh:22: Frames must be a positive integer"),
        (
            GOOD.replace(b"Frames: 2", b"Frames: 3"),
            r"bad\.bvh:25: Frames: 3 declared but 2 frame lines found \(truncated",
        ),
        (GOOD.replace(b"Frame Time: 0.02", b"Frame Time: -1"), r"bad\.bvh:23: Frame Time must be a positive number"),
        (GOOD.replace(b"Frame Time: 0.02", b"Frame Time: abc"), r"bad\.bvh:23: Frame Time"),
        (GOOD.replace(b"8 9 10 11\n", b"8 x9 10 11\n", 1), r"bad\.bvh:24: not a number: 'x9'"),
        (GOOD.replace(b"8 9 10 11\n", b"8 9\x00 10 11\n", 1), r"bad\.bvh:24: not a number: '9\\x00'"),
        (GOOD.replace(b"CHANNELS 3 Zrotation", b"CHANNELS 3 Wrotation"), r"bad\.bvh:9: unknown channel 'Wrotation'"),
        (GOOD.replace(b"OFFSET 0 10 0", b"OFFSET 0 ten 0"), r"bad\.bvh:8: OFFSET needs 3 numbers"),
        (GOOD.replace(b"JOINT Head", b"JOINT Chest"), r"bad\.bvh:10: duplicate joint name 'Chest'"),
        (b"\x89PNG\r\n\x1a\n\x00\x00binary", r"bad\.bvh:1: not a BVH file"),
        (GOOD.replace(b"Frames: 2", "Frames: \u00b2".encode()), r"bad\.bvh:22: Frames must be a positive integer"),
        (GOOD.replace(b"CHANNELS 3 Z", "CHANNELS \u00b2 Z".encode(), 1), r"bad\.bvh:9: CHANNELS count must be 0\.\.6"),
        (b"", r"bad\.bvh:1: not a BVH file"),
    ],
)
def test_bad_input_names_file_and_line(tmp_path: Path, data: bytes, message: str):
    path = tmp_path / "bad.bvh"
    path.write_bytes(data)
    with pytest.raises(InputError, match=message):
        load_bvh(path)


def test_missing_file_is_input_error(tmp_path: Path):
    with pytest.raises(InputError, match="missing.bvh: cannot read"):
        read_bvh(tmp_path / "missing.bvh")


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    edits=st.lists(
        st.tuples(st.integers(0, len(GOOD)), st.integers(0, 8), st.binary(max_size=6)), min_size=1, max_size=4
    )
)
def test_fuzz_mutations_raise_only_input_error(edits):
    data = bytearray(GOOD)
    for position, delete, insert in edits:
        data[position : position + delete] = insert
    try:
        motion = bvh_to_motion(parse_bvh(bytes(data), "fuzz.bvh"), "fuzz")
    except InputError:
        return
    assert np.all(np.isfinite(motion.joint_pos_w))


@settings(max_examples=150, deadline=None)
@given(
    st.text(max_size=200).map(str.encode)
    | st.binary(max_size=400)
    | st.text(
        alphabet="HIERARCHY ROOT JOINT{}OFFSET CHANNELS 6 Xposition\nMOTION Frames: 1 Frame Time 0.1-e", max_size=300
    ).map(str.encode)
)
def test_fuzz_random_bytes_raise_only_input_error(data: bytes):
    try:
        parse_bvh(data, "fuzz.bvh")
    except InputError:
        pass


def test_facing_yaw_follows_walking_direction(lafan_dir: Path):
    from crossbfm.datasets.human import facing_yaw_rad

    motion = load_bvh(lafan_dir / "walk4_subject1.bvh")
    yaw = facing_yaw_rad(motion)
    velocity = np.gradient(motion.root_pos_w[:, :2], motion.dt_s, axis=0)
    speed = np.linalg.norm(velocity, axis=-1)
    walking = speed > 0.5
    heading = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    agreement = np.sum(heading[walking] * velocity[walking], -1) / speed[walking]
    assert walking.sum() > 1000 and np.median(agreement) > 0.95
