"""BVH motion files: a strict, fast reader, a deterministic writer and the conversion to the world frame.

* Any channel order per joint, position channels on any joint (the root's 6, or 6-channel
  non-root joints), CRLF or LF line endings, the file's own offsets.
* A joint with position channels uses them as its translation (components without a channel
  keep the ``OFFSET`` value); rotation channels compose intrinsically in the listed order
  (``Zrotation Yrotation Xrotation`` is ``R = Rz @ Ry @ Rx``).
* :func:`bvh_to_motion` converts to the project's world frame: Z-up, right-handed, metres, global
  rotations as ``wxyz`` quaternions. A Y-up source (LAFAN1) goes through the proper rotation
  ``(x, y, z) -> (x, -z, y)``; ``length_scale_m`` turns file units into metres (0.01 for cm).
* The motion section is tokenized with numpy and converted by Arrow's string-to-float cast (the
  same bits as ``float()``), with no Python work per frame; the quaternion conversion and FK run
  on whole-clip component planes (``benchmarks/ingest.py``). Only when something is wrong does a
  slow pass find the first bad line.

Every problem raises :class:`crossbfm.errors.InputError` naming ``file:line``.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from crossbfm.datasets.human import HumanMotion, Skeleton, forward_kinematics
from crossbfm.errors import InputError
from crossbfm.rotations import quat_planes_from_intrinsic_axes

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
YUP_TO_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""Proper rotation taking a Y-up frame to Z-up: ``(x, y, z) -> (x, -z, y)``."""

_MOTION_RE = re.compile(rb"^[ \t]*MOTION[ \t]*\r?$", re.MULTILINE)
_DIGITS_RE = re.compile(r"[0-9]+")  # str.isdigit() also accepts superscripts that int() rejects


@dataclass(frozen=True, eq=False)
class BvhFile:
    """A BVH file as written: file units, file axes, Euler angles in degrees.

    Attributes:
        source: File name used in messages.
        joint_names, parents: The hierarchy (End Sites excluded), parents before children.
        offsets: ``(J, 3)`` ``OFFSET`` of every joint, file units and axes.
        channels: Channel names of every joint, in file order.
        end_sites: ``{joint index: (3,) End Site offset}``.
        frame_time_s: ``Frame Time`` [s].
        values: ``(T, C)`` motion values, one row per frame, joints' channels concatenated.
    """

    source: str
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_sites: Mapping[int, np.ndarray]
    frame_time_s: float
    values: np.ndarray

    @property
    def num_frames(self) -> int:
        return self.values.shape[0]

    @property
    def fps(self) -> float:
        """``1 / Frame Time``, snapped to the nearest integer within 0.01 Hz (files store 0.033333)."""
        fps = 1.0 / self.frame_time_s
        return float(round(fps)) if abs(fps - round(fps)) < 0.01 else fps

    @cached_property
    def _column_starts(self) -> tuple[int, ...]:
        """First column of ``values`` of every joint, then the column count."""
        return tuple(itertools.accumulate((len(c) for c in self.channels), initial=0))

    def channel_columns(self, joint: int) -> range:
        """Columns of ``values`` that belong to ``joint``."""
        return range(self._column_starts[joint], self._column_starts[joint + 1])


class _Tokens:
    """Header tokens with their line numbers, consumed in order."""

    def __init__(self, source: str, header: str) -> None:
        self.source = source
        self.items = [(tok, n) for n, line in enumerate(header.splitlines(), 1) for tok in line.split()]
        self.pos = 0
        self.last_line = header.count("\n") + 1

    def error(self, message: str, line: int | None = None) -> InputError:
        return InputError(f"{self.source}:{line or self.line}: {message}")

    @property
    def line(self) -> int:
        return self.items[self.pos][1] if self.pos < len(self.items) else self.last_line

    def next(self, what: str) -> str:
        if self.pos >= len(self.items):
            raise self.error(f"unexpected end of hierarchy, expected {what}")
        tok = self.items[self.pos][0]
        self.pos += 1
        return tok

    def expect(self, word: str) -> None:
        line = self.line
        tok = self.next(repr(word))
        if tok != word:
            raise self.error(f"expected {word!r}, found {tok!r}", line)

    def floats(self, count: int, what: str) -> np.ndarray:
        line = self.line
        toks = [self.next(what) for _ in range(count)]
        try:
            values = np.array([float(t) for t in toks])
        except ValueError:
            raise self.error(f"{what} needs {count} numbers, found {' '.join(toks)!r}", line) from None
        if not np.all(np.isfinite(values)):
            raise self.error(f"{what} is not finite: {' '.join(toks)}", line)
        return values


def _parse_hierarchy(tokens: _Tokens) -> tuple[list, list, list, list, dict]:
    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[tuple[str, ...]] = []
    end_sites: dict[int, np.ndarray] = {}
    tokens.expect("HIERARCHY")
    tokens.expect("ROOT")
    stack: list[int] = []
    keyword = "ROOT"
    while True:
        if keyword in ("ROOT", "JOINT"):
            line = tokens.line
            name = tokens.next("a joint name")
            if name in names:
                raise tokens.error(f"duplicate joint name {name!r}", line)
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append(np.zeros(3))
            channels.append(())
            stack.append(len(names) - 1)
            tokens.expect("{")
        elif keyword == "OFFSET":
            offsets[stack[-1]] = tokens.floats(3, "OFFSET")
        elif keyword == "CHANNELS":
            line = tokens.line
            count_tok = tokens.next("a channel count")
            if not _DIGITS_RE.fullmatch(count_tok) or int(count_tok) > 6:
                raise tokens.error(f"CHANNELS count must be 0..6, found {count_tok!r}", line)
            names_here = tuple(tokens.next("a channel name") for _ in range(int(count_tok)))
            for channel in names_here:
                if channel not in POSITION_CHANNELS + ROTATION_CHANNELS:
                    valid = list(POSITION_CHANNELS + ROTATION_CHANNELS)
                    raise tokens.error(f"unknown channel {channel!r} (CHANNELS {count_tok}); valid: {valid}", line)
            if len(set(names_here)) != len(names_here):
                raise tokens.error(f"repeated channel in {names_here}", line)
            channels[stack[-1]] = names_here
        elif keyword == "End":
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            end_sites[stack[-1]] = tokens.floats(3, "End Site OFFSET")
            tokens.expect("}")
        elif keyword == "}":
            stack.pop()
            if not stack:
                break
        else:
            raise tokens.error(f"unexpected {keyword!r} in joint {names[stack[-1]]!r}", tokens.items[tokens.pos - 1][1])
        keyword = tokens.next("'}' closing the hierarchy")
    if tokens.pos < len(tokens.items):
        tok, line = tokens.items[tokens.pos]
        raise tokens.error(f"unexpected {tok!r} after the root joint (one ROOT per file)", line)
    return names, parents, offsets, channels, end_sites


def _header_value(source: str, line_text: bytes, line: int, key: str) -> str:
    text = line_text.decode("utf-8", errors="replace").strip()
    if not text.startswith(key):
        raise InputError(f"{source}:{line}: expected {key!r}, found {text[:40]!r}")
    return text[len(key) :].strip()


def parse_bvh(data: bytes, source: str = "<bytes>") -> BvhFile:
    """Parse BVH bytes; ``source`` names the file in error messages."""
    match = _MOTION_RE.search(data)
    if match is None:
        raise InputError(f"{source}:1: not a BVH file (no MOTION section)")
    tokens = _Tokens(source, data[: match.start()].decode("utf-8", errors="replace"))
    names, parents, offsets, channels, end_sites = _parse_hierarchy(tokens)
    motion_line = data.count(b"\n", 0, match.start()) + 1
    line_ends = []  # of the MOTION, Frames: and Frame Time: lines
    for _ in range(3):
        line_ends.append(data.find(b"\n", line_ends[-1] + 1 if line_ends else match.end()))
        if line_ends[-1] < 0:
            raise InputError(f"{source}:{motion_line}: truncated after MOTION (needs Frames:, Frame Time: and data)")
    frames_text = _header_value(source, data[line_ends[0] + 1 : line_ends[1]], motion_line + 1, "Frames:")
    frame_time_text = _header_value(source, data[line_ends[1] + 1 : line_ends[2]], motion_line + 2, "Frame Time:")
    if not _DIGITS_RE.fullmatch(frames_text) or int(frames_text) == 0:
        raise InputError(f"{source}:{motion_line + 1}: Frames must be a positive integer, found {frames_text!r}")
    try:
        frame_time_s = float(frame_time_text)
    except ValueError:
        frame_time_s = float("nan")
    if not (np.isfinite(frame_time_s) and frame_time_s > 0):
        raise InputError(f"{source}:{motion_line + 2}: Frame Time must be a positive number, found {frame_time_text!r}")
    num_channels = sum(len(c) for c in channels)
    motion = memoryview(data)[line_ends[2] + 1 :]  # the frame lines, not copied
    values = _parse_motion(source, motion, motion_line + 3, int(frames_text), num_channels)
    return BvhFile(
        source=source,
        joint_names=tuple(names),
        parents=tuple(parents),
        offsets=np.array(offsets).reshape(-1, 3),
        channels=tuple(channels),
        end_sites=end_sites,
        frame_time_s=frame_time_s,
        values=values,
    )


def _parse_motion(source: str, data: memoryview, first_line: int, num_frames: int, num_channels: int) -> np.ndarray:
    """``(T, C)`` values of the motion lines; ``first_line`` is the file line of ``data[0]``.

    Fast path: :func:`_motion_table`. Anything unexpected goes to :func:`_diagnose`, which finds
    the first bad line.
    """
    if num_channels == 0:
        raise InputError(f"{source}:{first_line}: the hierarchy declares no channels")
    values = _motion_table(data, num_channels)
    if values is None or values.shape != (num_frames, num_channels):
        _diagnose(source, bytes(data), first_line, num_frames, num_channels)
        raise InputError(
            f"{source}:{first_line}: motion values could not be parsed as {num_channels} numbers per frame"
        )
    finite = np.isfinite(values)
    if not finite.all():
        row, col = np.argwhere(~finite)[0]
        line = first_line + _row_line_offsets(bytes(data))[row]
        raise InputError(f"{source}:{line}: frame {row} value {col} is {values[row, col]} (NaN/inf)")
    return values


def _motion_table(data: memoryview, num_channels: int) -> np.ndarray | None:
    """``(rows, num_channels)`` numbers of whitespace-separated text, or ``None`` if it is not such a table.

    Tokens are found with numpy: one starts where a byte above ``' '`` follows one at or below it.
    Token ``k`` is handed to Arrow as the bytes from its start to the next token's, trailing ASCII
    whitespace trimmed, and Arrow's string-to-float cast converts all of them (correctly rounded,
    like ``float()`` and ``np.loadtxt``: the same bits) with no Python work per value. Any other
    byte -- a control byte, a letter -- stays in some token and fails the cast. ``None`` when a
    token is not a number or a non-blank line does not hold ``num_channels`` values.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    text = np.frombuffer(data, np.uint8)
    in_token = text > 32
    starts = np.flatnonzero(in_token[1:] > in_token[:-1]) + 1
    if len(text) and in_token[0]:
        starts = np.concatenate([[0], starts])
    if len(starts) == 0 or bytes(data[: starts[0]]).strip():  # nothing, or stray bytes before the first token
        return None
    per_line = np.diff(np.concatenate([[0], np.searchsorted(starts, np.flatnonzero(text == 10)), [len(starts)]]))
    if np.any(per_line[per_line > 0] != num_channels):
        return None
    spans = pa.Array.from_buffers(
        pa.large_string(), len(starts), [None, pa.py_buffer(np.append(starts, len(data))), pa.py_buffer(data)]
    )
    try:
        values = pc.cast(pc.ascii_rtrim_whitespace(spans), pa.float64())
    except pa.ArrowInvalid:
        return None
    return values.to_numpy().reshape(-1, num_channels)


def _row_line_offsets(data: bytes) -> np.ndarray:
    """Line offset (from ``data``'s first line) of every non-blank line."""
    return np.array([n for n, line in enumerate(data.split(b"\n")) if line.strip()], dtype=np.int64)


def _diagnose(source: str, data: bytes, first_line: int, num_frames: int, num_channels: int) -> None:
    """Raise :class:`InputError` at the first line with a wrong value count or a non-number."""
    lines = data.split(b"\n")
    rows = 0
    for n, line in enumerate(lines):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != num_channels:
            raise InputError(
                f"{source}:{first_line + n}: frame {rows} has {len(tokens)} values, "
                f"the hierarchy declares {num_channels} channels"
            )
        for tok in tokens:
            try:
                float(tok)
            except ValueError:
                shown = tok.decode("utf-8", errors="replace")[:40]
                raise InputError(f"{source}:{first_line + n}: not a number: {shown!r}") from None
        rows += 1
    if rows != num_frames:
        last = first_line + max(n for n, line in enumerate(lines) if line.strip()) if rows else first_line
        raise InputError(
            f"{source}:{last}: Frames: {num_frames} declared but {rows} frame lines found"
            + (" (truncated file)" if rows < num_frames else "")
        )


def read_bvh(path: str | Path) -> BvhFile:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read BVH file: {exc.strerror}") from None
    return parse_bvh(data, source=str(path))


def bvh_to_motion(bvh: BvhFile, clip: str, *, length_scale_m: float = 0.01, up_axis: str = "Y") -> HumanMotion:
    """World-frame motion (Z-up metres, ``wxyz``) of a parsed file; vectorised FK over frames."""
    if up_axis not in ("Y", "Z"):
        raise InputError(f"{bvh.source}: up_axis must be 'Y' or 'Z', got {up_axis!r}")
    to_world = (YUP_TO_ZUP if up_axis == "Y" else np.eye(3)) * length_scale_m
    num_frames, num_joints = bvh.num_frames, len(bvh.joint_names)
    local_planes = np.empty((num_joints, 4, num_frames))  # joint-major wxyz planes: what FK reads fastest
    position_joints = [j for j, names in enumerate(bvh.channels) if set(names) & set(POSITION_CHANNELS)]
    translations = np.repeat(bvh.offsets[None, position_joints], num_frames, axis=0)  # (T, P, 3) file units
    groups: dict[tuple[str, ...], list[int]] = {}
    for j, names in enumerate(bvh.channels):
        for name, col in zip(names, bvh.channel_columns(j), strict=True):
            if name in POSITION_CHANNELS:
                translations[:, position_joints.index(j), POSITION_CHANNELS.index(name)] = bvh.values[:, col]
        groups.setdefault(tuple(n for n in names if n in ROTATION_CHANNELS), []).append(j)
    values_ct = np.ascontiguousarray(bvh.values.T)  # (C, T): channel rows gather fast
    for rotation_names, joints in groups.items():  # one vectorised Euler conversion per channel order
        if not rotation_names:
            local_planes[joints] = np.array([1.0, 0.0, 0.0, 0.0])[:, None]
            continue
        cols = [[bvh.channel_columns(j)[bvh.channels[j].index(name)] for j in joints] for name in rotation_names]
        # (k, J, T) radians, one contiguous plane per rotation channel; the product np.deg2rad computes
        # (same bits), without its slower loop
        angles = values_ct[cols]
        angles *= np.pi / 180.0
        axes_w = np.array([to_world[:, ROTATION_CHANNELS.index(name)] / length_scale_m for name in rotation_names])
        for component, plane in enumerate(quat_planes_from_intrinsic_axes(angles, axes_w)):
            local_planes[joints, component] = 0.0 if plane is None else plane
    skeleton = Skeleton(bvh.joint_names, bvh.parents, bvh.offsets @ to_world.T)
    translations_w = translations @ to_world.T
    root_pos_w = (
        translations_w[:, position_joints.index(0)] if 0 in position_joints else skeleton.offsets_m[[0] * num_frames]
    )
    joint_offsets_m = None
    if any(j > 0 for j in position_joints):  # per-frame offsets for joints with their own position channels
        joint_offsets_m = np.repeat(skeleton.offsets_m[None], num_frames, axis=0)
        joint_offsets_m[:, position_joints] = translations_w
    pos_w, quat_w = forward_kinematics(skeleton, root_pos_w, np.transpose(local_planes, (2, 0, 1)), joint_offsets_m)
    return HumanMotion(clip=clip, fps=bvh.fps, skeleton=skeleton, joint_pos_w=pos_w, joint_quat_w=quat_w)


def load_bvh(
    path: str | Path, clip: str | None = None, *, length_scale_m: float = 0.01, up_axis: str = "Y"
) -> HumanMotion:
    """Read a BVH file into world-frame motion; the clip name defaults to the file stem.

    The defaults fit LAFAN1 (Y-up, centimetres).
    """
    path = Path(path)
    return bvh_to_motion(read_bvh(path), clip or path.stem, length_scale_m=length_scale_m, up_axis=up_axis)


def format_bvh(bvh: BvhFile, newline: str = "\n") -> bytes:
    """Deterministic BVH text (tabs, ``%.6f`` values); ``parse_bvh(format_bvh(b))`` restores ``b``."""
    lines = ["HIERARCHY"]
    children: dict[int, list[int]] = {}
    for j, p in enumerate(bvh.parents):
        children.setdefault(p, []).append(j)

    def emit(j: int, depth: int) -> None:
        tab = "\t" * depth
        lines.append(f"{tab}{'ROOT' if depth == 0 else 'JOINT'} {bvh.joint_names[j]}")
        lines.append(f"{tab}{{")
        lines.append(f"{tab}\tOFFSET " + " ".join(f"{v:.6f}" for v in bvh.offsets[j]))
        if bvh.channels[j] or depth == 0:
            lines.append(f"{tab}\tCHANNELS {len(bvh.channels[j])} " + " ".join(bvh.channels[j]))
        for c in children.get(j, []):
            emit(c, depth + 1)
        if j in bvh.end_sites:
            lines.extend([f"{tab}\tEnd Site", f"{tab}\t{{"])
            lines.append(f"{tab}\t\tOFFSET " + " ".join(f"{v:.6f}" for v in bvh.end_sites[j]))
            lines.append(f"{tab}\t}}")
        lines.append(f"{tab}}}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {bvh.num_frames}", f"Frame Time: {bvh.frame_time_s:.9g}"]
    row_format = " ".join(["%.6f"] * bvh.values.shape[1])
    lines += [row_format % tuple(row) for row in bvh.values.tolist()]
    return (newline.join(lines) + newline).encode("ascii")
