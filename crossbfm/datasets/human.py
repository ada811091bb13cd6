"""Human motion in the toolkit's one world frame: skeletons, clips and forward kinematics.

Conventions (the whole project downstream of ingest):

* World frame: Z-up, right-handed, metres; time in seconds.
* Quaternions are ``wxyz``. ``joint_quat_w[t, j]`` is joint ``j``'s *global* rotation: it maps
  vectors in the joint's frame to the world, so a child sits at
  ``joint_pos_w[parent] + quat_rotate(joint_quat_w[parent], offsets_m[child])``.
* Skeleton offsets are given in the same Z-up convention, so the rest pose (every rotation the
  identity) is the source's rest pose expressed in Z-up metres. For LAFAN1 (Y-up centimetres)
  :mod:`crossbfm.datasets.bvh` applies the proper rotation ``(x, y, z)_Yup -> (x, -z, y)_Zup``
  to positions and offsets and conjugates rotations by it.

Joints are ordered so that every parent precedes its children (BVH order), which lets forward
kinematics run as one pass over joints, vectorised over frames.

Joint frames are the source's own: in LAFAN1 (and the synthetic corpus, which copies its
conventions) each joint's local x axis runs along its bone, so the Hips' x axis points *up* and
``rotations.quat_yaw(root_quat_w)`` is not a heading. Use :func:`facing_yaw_rad` (from the hip
joints' positions) for the direction the body faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossbfm.datasets.timeline import ClipTimeline
from crossbfm.rotations import quat_mul_planes, quat_rotate_planes


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A kinematic tree.

    Attributes:
        joint_names: ``(J,)`` unique names, parents before children.
        parents: ``(J,)`` index of each joint's parent, ``-1`` for the root (joint 0 only).
        offsets_m: ``(J, 3)`` float64 offset of each joint from its parent in the parent's frame
            (Z-up metres). The root's offset is its rest position (BVH ``OFFSET``).
    """

    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets_m: np.ndarray

    def __post_init__(self) -> None:
        offsets = np.array(self.offsets_m, dtype=np.float64)  # private copy
        offsets.setflags(write=False)
        object.__setattr__(self, "offsets_m", offsets)
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        object.__setattr__(self, "parents", tuple(int(p) for p in self.parents))
        num = len(self.joint_names)
        if len(set(self.joint_names)) != num:
            raise ValueError(f"duplicate joint names in {self.joint_names}")
        if len(self.parents) != num or offsets.shape != (num, 3):
            raise ValueError(
                f"skeleton with {num} joints needs {num} parents and ({num}, 3) offsets, "
                f"got {len(self.parents)} parents and offsets {offsets.shape}"
            )
        if num == 0 or self.parents[0] != -1:
            raise ValueError("joint 0 must be the root (parent -1)")
        for j, p in enumerate(self.parents[1:], start=1):
            if not 0 <= p < j:
                raise ValueError(f"joint {self.joint_names[j]!r} has parent {p}; parents must precede children")

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def index(self, name: str) -> int:
        """Index of joint ``name``; the error lists the valid names."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"no joint {name!r}; joints: {list(self.joint_names)}") from None

    def children(self, joint: int) -> tuple[int, ...]:
        return tuple(j for j, p in enumerate(self.parents) if p == joint)

    @property
    def bone_lengths_m(self) -> np.ndarray:
        """``(J,)`` distance of each joint from its parent (0 for the root)."""
        lengths = np.linalg.norm(self.offsets_m, axis=-1)
        lengths[0] = 0.0
        return lengths

    def to_json(self) -> dict:
        return {
            "joint_names": list(self.joint_names),
            "parents": list(self.parents),
            "offsets_m": self.offsets_m.tolist(),
        }

    @classmethod
    def from_json(cls, data: dict) -> Skeleton:
        return cls(tuple(data["joint_names"]), tuple(data["parents"]), np.asarray(data["offsets_m"]))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Skeleton):
            return NotImplemented
        return (
            self.joint_names == other.joint_names
            and self.parents == other.parents
            and np.array_equal(self.offsets_m, other.offsets_m)
        )

    def __hash__(self) -> int:
        return hash((self.joint_names, self.parents, self.offsets_m.tobytes()))


@dataclass(frozen=True, eq=False)
class HumanMotion(ClipTimeline):
    """One clip of human motion in the world frame (Z-up metres, ``wxyz`` quaternions).

    Attributes:
        clip: Clip name (``dance1_subject2``).
        fps: Frame rate [Hz].
        skeleton: The kinematic tree the poses belong to.
        joint_pos_w: ``(T, J, 3)`` float64 global joint positions [m].
        joint_quat_w: ``(T, J, 4)`` float64 global joint rotations, ``wxyz``, unit norm.
        start_frame: Index of frame 0 of these arrays in the source clip (non-zero for a time
            slice read from an MCAP file); ``timestamps_s`` counts from the clip's start.
    """

    clip: str
    fps: float
    skeleton: Skeleton
    joint_pos_w: np.ndarray
    joint_quat_w: np.ndarray
    start_frame: int = 0

    def __post_init__(self) -> None:
        pos = np.asarray(self.joint_pos_w, dtype=np.float64)
        quat = np.asarray(self.joint_quat_w, dtype=np.float64)
        num_joints = self.skeleton.num_joints
        if pos.ndim != 3 or pos.shape[1:] != (num_joints, 3):
            raise ValueError(f"clip {self.clip!r}: joint_pos_w must be (T, {num_joints}, 3), got {pos.shape}")
        if quat.shape != pos.shape[:2] + (4,):
            raise ValueError(f"clip {self.clip!r}: joint_quat_w must be {pos.shape[:2] + (4,)}, got {quat.shape}")
        if not self.fps > 0:
            raise ValueError(f"clip {self.clip!r}: fps must be positive, got {self.fps}")
        object.__setattr__(self, "joint_pos_w", pos)
        object.__setattr__(self, "joint_quat_w", quat)
        object.__setattr__(self, "fps", float(self.fps))

    @property
    def num_frames(self) -> int:
        return self.joint_pos_w.shape[0]

    @property
    def dt_s(self) -> float:
        return 1.0 / self.fps

    @property
    def duration_s(self) -> float:
        """Time spanned by the frames, ``num_frames / fps`` (each frame lasts ``dt_s``)."""
        return self.num_frames / self.fps

    @property
    def root_pos_w(self) -> np.ndarray:
        """``(T, 3)`` root (pelvis) position [m]."""
        return self.joint_pos_w[:, 0]

    @property
    def root_quat_w(self) -> np.ndarray:
        """``(T, 4)`` root rotation, ``wxyz``."""
        return self.joint_quat_w[:, 0]

    def joint(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``((T, 3), (T, 4))`` position and rotation of joint ``name``."""
        j = self.skeleton.index(name)
        return self.joint_pos_w[:, j], self.joint_quat_w[:, j]

    def slice_frames(self, start: int, stop: int) -> HumanMotion:
        """Frames ``[start, stop)`` of these arrays (indices relative to ``start_frame``)."""
        start, stop, _ = slice(start, stop).indices(self.num_frames)
        return HumanMotion(
            clip=self.clip,
            fps=self.fps,
            skeleton=self.skeleton,
            joint_pos_w=self.joint_pos_w[start:stop],
            joint_quat_w=self.joint_quat_w[start:stop],
            start_frame=self.start_frame + start,
        )


def forward_kinematics(
    skeleton: Skeleton,
    root_pos_w: np.ndarray,
    local_quat: np.ndarray,
    joint_offsets_m: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Global joint poses from a root trajectory and local joint rotations.

    One pass over joints (parents first), each joint a whole-clip step on component planes
    (:func:`crossbfm.rotations.quat_mul_planes`): every operation works on contiguous ``(T,)`` rows.
    Rotations are held joint-major, ``(J, 4, T)``: pass ``local_quat`` as a view of such an array
    (``np.transpose(planes, (2, 0, 1))``) and it is read without a copy; any other layout is
    copied once.

    Args:
        skeleton: The tree (offsets in Z-up metres).
        root_pos_w: ``(T, 3)`` root position [m].
        local_quat: ``(T, J, 4)`` rotation of each joint relative to its parent, ``wxyz``
            (the root's is its global rotation).
        joint_offsets_m: Optional ``(T, J, 3)`` per-frame offsets that replace
            ``skeleton.offsets_m`` (BVH joints that carry their own position channels).

    Returns:
        ``joint_pos_w (T, J, 3)`` and ``joint_quat_w (T, J, 4)``, C-contiguous.
    """
    num_frames, num_joints = local_quat.shape[:2]
    local = np.ascontiguousarray(np.transpose(local_quat, (1, 2, 0)))  # (J, 4, T)
    pos = np.empty((num_joints, 3, num_frames))
    quat = np.empty((num_joints, 4, num_frames))
    pos[0] = np.transpose(root_pos_w)
    quat[0] = local[0]
    if joint_offsets_m is None:
        offsets = skeleton.offsets_m.tolist()  # (J, 3) scalars
    else:
        offsets = np.transpose(joint_offsets_m, (1, 2, 0))  # (J, 3, T) rows
    for j in range(1, num_joints):
        p = skeleton.parents[j]
        np.add(pos[p], quat_rotate_planes(list(quat[p]), list(offsets[j])), out=pos[j])
        quat_mul_planes(list(quat[p]), list(local[j]), out=list(quat[j]))
    return _frame_major(pos), _frame_major(quat)


def _frame_major(planes: np.ndarray) -> np.ndarray:
    """``(J, k, T)`` joint-major planes as a C-contiguous ``(T, J, k)`` array (one 2-D transpose)."""
    num_joints, k, num_frames = planes.shape
    return np.ascontiguousarray(planes.reshape(num_joints * k, num_frames).T).reshape(num_frames, num_joints, k)


def facing_yaw_rad(motion: HumanMotion, left: str = "LeftUpLeg", right: str = "RightUpLeg") -> np.ndarray:
    """``(T,)`` heading [rad] about world Z: the horizontal direction ``(left - right hip) x up``."""
    across_w = motion.joint(left)[0] - motion.joint(right)[0]  # (T, 3), points to the body's left
    return np.arctan2(-across_w[:, 0], across_w[:, 1])  # forward = (across_y, -across_x)
