"""forward_kinematics on component planes against the plain per-joint quat_mul / quat_rotate chain."""

from __future__ import annotations

import numpy as np
import pytest

from crossbfm.datasets.human import Skeleton, forward_kinematics
from crossbfm.rotations import quat_mul, quat_normalize, quat_rotate


def _chain(skeleton: Skeleton, root_pos_w, local_quat, joint_offsets_m=None):
    """The straightforward FK: one joint at a time on ``(T, 4)`` / ``(T, 3)`` arrays."""
    num_frames, num_joints = local_quat.shape[:2]
    pos = np.empty((num_frames, num_joints, 3))
    quat = np.empty((num_frames, num_joints, 4))
    pos[:, 0], quat[:, 0] = root_pos_w, local_quat[:, 0]
    for j in range(1, num_joints):
        p = skeleton.parents[j]
        offset = skeleton.offsets_m[j] if joint_offsets_m is None else joint_offsets_m[:, j]
        pos[:, j] = pos[:, p] + quat_rotate(quat[:, p], np.broadcast_to(offset, (num_frames, 3)))
        quat[:, j] = quat_mul(quat[:, p], local_quat[:, j])
    return pos, quat


def _random_tree(rng: np.random.Generator, num_joints: int) -> Skeleton:
    parents = [-1] + [int(rng.integers(0, j)) for j in range(1, num_joints)]
    offsets = rng.normal(size=(num_joints, 3))
    offsets[rng.random((num_joints, 3)) < 0.2] = 0.0  # zero components, as real skeletons have
    return Skeleton(tuple(f"j{j}" for j in range(num_joints)), tuple(parents), offsets)


@pytest.mark.parametrize("per_frame_offsets", [False, True])
@pytest.mark.parametrize("planes_layout", [False, True])
def test_bit_identical_to_the_per_joint_chain(per_frame_offsets: bool, planes_layout: bool):
    rng = np.random.default_rng(3)
    num_frames, num_joints = 157, 9
    skeleton = _random_tree(rng, num_joints)
    local = quat_normalize(rng.normal(size=(num_frames, num_joints, 4)))
    root = rng.normal(size=(num_frames, 3))
    offsets = rng.normal(size=(num_frames, num_joints, 3)) if per_frame_offsets else None
    expected_pos, expected_quat = _chain(skeleton, root, local, offsets)
    # the joint-major (J, 4, T) layout bvh_to_motion passes, or a plain (T, J, 4) array
    given = np.transpose(np.ascontiguousarray(np.transpose(local, (1, 2, 0))), (2, 0, 1)) if planes_layout else local
    pos, quat = forward_kinematics(skeleton, root, given, offsets)
    assert pos.flags.c_contiguous and quat.flags.c_contiguous
    assert pos.tobytes() == expected_pos.tobytes() and quat.tobytes() == expected_quat.tobytes()
