"""The retargeter's pool of IK backends (one built per robot, settings and time step, reused by the
next clip): a reused backend gives the output of a new one byte for byte, and no backend serves two
clips at once."""

from __future__ import annotations

from pathlib import Path

import pytest

from crossbfm.datasets.bvh import load_bvh
from crossbfm.retarget import retargeter
from crossbfm.retarget.base import IKSettings
from crossbfm.retarget.retargeter import make_backend, retarget_clip
from crossbfm.robots import compile_robot


@pytest.fixture(scope="module")
def g1():
    return compile_robot("g1")


@pytest.mark.parametrize("backend", ["mink", "placo"])
def test_a_reused_backend_gives_a_new_backends_output(lafan_dir: Path, g1, backend: str):
    dance = load_bvh(lafan_dir / "dance1_subject1.bvh").slice_frames(100, 160)
    walk = load_bvh(lafan_dir / "walk4_subject1.bvh").slice_frames(0, 60)
    new = retarget_clip(walk, g1, backend=make_backend(backend, g1, IKSettings(), walk.dt_s))
    retarget_clip(dance, g1, backend=backend)  # leaves a used backend in the pool
    key = (backend, g1, IKSettings(), walk.dt_s)
    used = retargeter._IDLE_BACKENDS[key][-1]
    reused = retarget_clip(walk, g1, backend=backend)
    assert retargeter._IDLE_BACKENDS[key][-1] is used  # the same instance served the clip and is back
    assert reused.motion.qpos.tobytes() == new.motion.qpos.tobytes()
    assert reused.motion.qvel.tobytes() == new.motion.qvel.tobytes()
    assert reused.metrics == new.metrics


def test_a_backend_serves_one_clip_at_a_time(g1):
    key = ("mink", g1, IKSettings(max_iterations=3), 1 / 30)
    first = retargeter._take_backend(key)
    second = retargeter._take_backend(key)  # the first is still out
    assert second is not first
    retargeter._return_backend(key, first)
    assert retargeter._take_backend(key) is first
