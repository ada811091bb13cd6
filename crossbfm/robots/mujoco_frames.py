"""MuJoCo's kinematics of every frame of a motion in one compiled loop.

A per-frame loop in Python (``data.qpos[:] = qpos[t]``, ``mj_kinematics``, the fields copied out)
spends a third or more of its time outside MuJoCo, in the interpreter and the bindings' argument
checks. Here a numba loop writes each frame's state into the ``MjData``, calls the MuJoCo
library's own functions (the library the ``mujoco`` bindings load, made visible to numba's
linker; the calls are compiled as calls to its exported symbols, so the compiled loop is cached
on disk) and copies the requested fields out: the numbers are MuJoCo's, bit for bit. On a
retargeted G1 walk (2-core machine, one process, the two alternating, best of 7): the
retarget's pose pass 5.5 -> 4.0 µs a frame, body poses and velocities (``mj_comPos``,
``mj_comVel``) 11.0 -> 5.8 µs.

:func:`contact_counts` does the same for ``mj_collision`` on chosen frames, with a per-frame set
of collidable geoms (the retarget's self-contacts on the frames the separation screen leaves),
reading ``ncon`` through a view on the ``mjData`` struct. Besides the geoms' bits it masks the
bodies' (``body_contype``/``body_conaffinity``, the OR over their geoms, which MuJoCo's broadphase
filters bodies on). On the unproven frames of a retargeted walk (best of 7, same process), that
takes ``mj_kinematics`` plus ``mj_collision`` from 29.6 to 24.5 µs a frame on G1 (mostly two mesh
pairs) and from 14.1 to 12.9 on T1.

``mj_kinematics``, ``mj_comPos``, ``mj_comVel`` and ``mj_collision`` raise no MuJoCo error on a
compiled model (a contact buffer overflow is a warning); one raised inside the loop would not
reach Python as an exception.
"""

from __future__ import annotations

import ctypes
import functools
import sys
from collections.abc import Sequence
from pathlib import Path

import numba
import numpy as np
from llvmlite import binding, ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic


@functools.cache
def _load_mujoco_library() -> None:
    """Make the MuJoCo library of the ``mujoco`` package (the copy its bindings run) resolvable by numba's linker."""
    import mujoco

    version = mujoco.__version__
    name = {"darwin": f"libmujoco.{version}.dylib", "win32": "mujoco.dll"}.get(sys.platform, f"libmujoco.so.{version}")
    path = Path(mujoco.__file__).parent / name
    if not path.is_file():
        raise RuntimeError(f"the mujoco package {version} has no library {path}")
    binding.load_library_permanently(str(path))


@intrinsic
def _mj_call(typingctx, name, model_address, data_address):
    """``name(m, d)`` for a MuJoCo function ``void name(const mjModel* m, mjData* d)`` named by a string literal."""
    if not isinstance(name, types.StringLiteral):
        return None
    symbol = name.literal_value

    def codegen(context, builder, signature, args):
        pointer = ir.IntType(8).as_pointer()
        function = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [pointer, pointer]), symbol
        )
        builder.call(function, [builder.inttoptr(args[1], pointer), builder.inttoptr(args[2], pointer)])
        return context.get_dummy_value()

    return types.void(name, model_address, data_address), codegen


@numba.njit(cache=True)
def _frames(
    model_address, data_address, qpos, qvel, data_qpos, data_qvel, velocities, fields, outputs
):  # pragma: no cover (compiled)
    for t in range(qpos.shape[0]):
        data_qpos[:] = qpos[t]
        _mj_call("mj_kinematics", model_address, data_address)
        if velocities:
            data_qvel[:] = qvel[t]
            _mj_call("mj_comPos", model_address, data_address)
            _mj_call("mj_comVel", model_address, data_address)
        for i in range(len(fields)):
            outputs[i][t] = fields[i]


def kinematics_frames(
    model, data, qpos: np.ndarray, fields: Sequence[str], qvel: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Per frame ``t``: ``qpos[t]`` into ``data``, ``mj_kinematics`` (with ``qvel``: ``qvel[t]`` too,
    then ``mj_comPos`` and ``mj_comVel``), and the ``data`` fields named in ``fields`` copied out.

    Args:
        qpos: ``(T, nq)``; qvel: ``(T, nv)`` or ``None``.
        fields: float ``MjData`` fields (``xpos``, ``geom_xmat``, ``cvel``, ...).

    Returns:
        ``{field: (T, *shape)}`` (``xpos``: ``(T, nbody, 3)``); ``data`` holds the last frame after.
    """
    qpos = _motion_qpos(model, qpos)
    num_frames = len(qpos)
    velocities = qvel is not None
    if velocities:
        qvel = np.ascontiguousarray(qvel, dtype=np.float64)
        if qvel.shape != (num_frames, model.nv):
            raise ValueError(f"qvel must be ({num_frames}, {model.nv}), got {qvel.shape}")
    if not fields:
        raise ValueError("no MjData fields to copy out")
    views = [getattr(data, name) for name in fields]
    for name, view in zip(fields, views, strict=True):
        if not isinstance(view, np.ndarray) or view.dtype != np.float64 or not view.flags.c_contiguous:
            raise ValueError(f"MjData field {name!r} is not a contiguous float64 array")
    results = {name: np.empty((num_frames, *view.shape)) for name, view in zip(fields, views, strict=True)}
    if num_frames:
        _load_mujoco_library()
        _frames(
            model._address,
            data._address,
            qpos,
            qvel if velocities else np.empty((num_frames, 0)),
            data.qpos,
            data.qvel,
            velocities,
            tuple(view.reshape(-1) for view in views),
            tuple(result.reshape(num_frames, -1) for result in results.values()),
        )
    return results


@numba.njit(cache=True)
def _contact_counts(
    model_address,
    data_address,
    qpos,
    frames,
    collidable,
    own_contype,
    own_conaffinity,
    contype,
    conaffinity,
    geom_body,
    body_contype,
    body_conaffinity,
    data_qpos,
    ncon,
    contacts,
):  # pragma: no cover (compiled)
    masked = collidable.shape[0] > 0
    for i in range(len(frames)):
        t = frames[i]
        data_qpos[:] = qpos[t]
        _mj_call("mj_kinematics", model_address, data_address)
        if masked:
            body_contype[:] = 0
            body_conaffinity[:] = 0
            for g in range(len(contype)):
                contype[g] = own_contype[g] if collidable[t, g] else 0
                conaffinity[g] = own_conaffinity[g] if collidable[t, g] else 0
                body_contype[geom_body[g]] |= contype[g]
                body_conaffinity[geom_body[g]] |= conaffinity[g]
        _mj_call("mj_collision", model_address, data_address)
        contacts[t] = ncon[0]


def contact_counts(
    model, data, qpos: np.ndarray, frames: np.ndarray, collidable: np.ndarray | None = None
) -> np.ndarray:
    """``(T,)`` MuJoCo's contact count (``ncon`` after ``mj_kinematics`` and ``mj_collision``) of
    each frame ``qpos[t]`` ``(T, nq)`` for ``t`` in ``frames``; zero on the other frames.

    With ``collidable`` ``(T, ngeom)`` bool, frame ``t`` collides with ``contype``/``conaffinity``
    kept on the geoms ``collidable[t]`` alone (zero on the rest); ``model``'s own bits are restored
    after. ``data`` holds the last frame's kinematics and contacts after.
    """
    qpos = _motion_qpos(model, qpos)
    num_frames = len(qpos)
    frames = np.asarray(frames, dtype=np.int64)
    if frames.size and (frames.min() < 0 or frames.max() >= num_frames):
        raise ValueError(f"frames must lie in [0, {num_frames}), got {frames.min()}..{frames.max()}")
    if collidable is None:
        collidable = np.zeros((0, model.ngeom), np.bool_)
    elif collidable.shape != (num_frames, model.ngeom):
        raise ValueError(f"collidable must be ({num_frames}, {model.ngeom}), got {collidable.shape}")
    contacts = np.zeros(num_frames, dtype=np.int64)
    if not frames.size:
        return contacts
    _load_mujoco_library()
    bits = (model.geom_contype, model.geom_conaffinity, model.body_contype, model.body_conaffinity)
    own_bits = [array.copy() for array in bits]
    try:
        _contact_counts(
            model._address, data._address, qpos, frames, np.ascontiguousarray(collidable, np.bool_), *own_bits[:2],
            *bits[:2], model.geom_bodyid, *bits[2:], data.qpos, _ncon_view(data), contacts,
        )  # fmt: skip
    finally:
        for array, own in zip(bits, own_bits, strict=True):
            array[:] = own
    return contacts


def _motion_qpos(model, qpos: np.ndarray) -> np.ndarray:
    """``qpos`` as a contiguous float64 ``(T, nq)`` array for the compiled loops, or a ``ValueError``."""
    qpos = np.ascontiguousarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos must be (T, {model.nq}), got {qpos.shape}")
    return qpos


def _ncon_view(data) -> np.ndarray:
    """A ``(1,)`` int32 array on ``data``'s ``ncon``, which the bindings expose as a Python int only;
    ``data`` must outlive the view.

    ``mjData`` declares ``ncon`` after the diagnostics that follow ``solver_fwdinv`` and before
    ``energy``, both of which the bindings expose as arrays on the struct: between the two, the
    one int32 that takes two values written through the bindings is ``ncon`` (restored after)."""
    import mujoco

    start = data.solver_fwdinv.ctypes.data + data.solver_fwdinv.nbytes
    span = data.energy.ctypes.data - start
    candidates: set[int] = set()
    if start % 4 == 0 and span > 0:
        own = data.ncon
        try:
            for i, probe in enumerate((0x2B5C1D3E, 0x1E4A6F27)):
                data.ncon = probe
                words = np.frombuffer(ctypes.string_at(start, span), np.int32)
                found = set(np.flatnonzero(words == probe).tolist())
                candidates = found if i == 0 else candidates & found
        finally:
            data.ncon = own
    if len(candidates) != 1:
        raise RuntimeError(f"cannot locate mjData.ncon in mujoco {mujoco.__version__}'s data layout")
    return np.ctypeslib.as_array((ctypes.c_int32 * 1).from_address(start + 4 * candidates.pop()))
