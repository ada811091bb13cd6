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

``mj_kinematics``, ``mj_comPos`` and ``mj_comVel`` raise no MuJoCo error on a compiled model;
one raised inside the loop would not reach Python as an exception.
"""

from __future__ import annotations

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
    num_frames = len(qpos)
    qpos = np.ascontiguousarray(qpos, dtype=np.float64)
    if qpos.shape != (num_frames, model.nq):
        raise ValueError(f"qpos must be (T, {model.nq}), got {qpos.shape}")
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
