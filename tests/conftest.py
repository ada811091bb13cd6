"""Shared fixtures. Real third-party data is read in place from ``$CROSSBFM_SHARED`` (default
``../shared``) and tests that need it skip with the reason when it is absent."""

from __future__ import annotations

import signal
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from crossbfm.paths import shared_dir


@pytest.fixture(scope="session")
def shared() -> Path:
    root = shared_dir()
    if not (root / "data").is_dir():
        pytest.skip(f"shared reference data not found at {root} (set CROSSBFM_SHARED)")
    return root


@pytest.fixture(scope="session")
def lafan_dir(shared: Path) -> Path:
    path = shared / "data" / "lafan1"
    if not any(path.glob("*.bvh")):
        pytest.skip(f"no LAFAN1 BVH clips in {path}")
    return path


SHAPES_XML = """<mujoco>
  <asset><mesh name="wedge" vertex="0 0 0  0.2 0 0  0 0.1 0  0 0 0.05  0.2 0 0.05  0 0.1 0.05  0.05 0.03 -0.02"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body pos="0 0 1"><freejoint/><geom type="sphere" size="0.11"/></body>
    <body pos="1 0 1"><freejoint/><geom type="capsule" size="0.05 0.2"/></body>
    <body pos="2 0 1"><freejoint/><geom type="ellipsoid" size="0.07 0.13 0.21"/></body>
    <body pos="3 0 1"><freejoint/><geom type="cylinder" size="0.09 0.17"/></body>
    <body pos="4 0 1"><freejoint/><geom type="box" size="0.05 0.12 0.23"/></body>
    <body pos="5 0 1"><freejoint/><geom type="mesh" mesh="wedge"/></body>
    <body pos="6 0 1"><freejoint/>
      <geom type="box" size="0.1 0.05 0.02" pos="0 0 -0.1"/><geom type="sphere" size="0.04" pos="0.1 0 0.05"/>
    </body>
  </worldbody>
</mujoco>"""


@dataclass(frozen=True)
class TumblingShapes:
    """Each primitive, a mesh and a two-geom body, tumbling at random heights above and through a floor.

    Attributes:
        model: the compiled :data:`SHAPES_XML`; bodies ``1 .. nbody - 1`` are the shapes.
        geom_xpos, geom_xmat: ``(T, ngeom, 3)``, ``(T, ngeom, 9)`` per frame.
        floor_distance_m: ``(T, nbody - 1)`` each body's distance from the floor plane, MuJoCo's
            (``mj_geomDistance``: its analytic plane colliders; ellipsoids and meshes through its
            convex solver), the least over the body's geoms; negative below the floor.
    """

    model: object
    geom_xpos: np.ndarray
    geom_xmat: np.ndarray
    floor_distance_m: np.ndarray


@pytest.fixture(scope="session")
def tumbling_shapes() -> TumblingShapes:
    import mujoco

    model = mujoco.MjModel.from_xml_string(SHAPES_XML)
    data = mujoco.MjData(model)
    floor = model.geom("floor").id
    rng = np.random.default_rng(2)
    frames, bodies = 50, model.nbody - 1
    geom_xpos, geom_xmat = np.empty((frames, model.ngeom, 3)), np.empty((frames, model.ngeom, 9))
    distance = np.empty((frames, bodies))
    for t in range(frames):
        quat = rng.normal(size=(bodies, 4))
        data.qpos.reshape(-1, 7)[:, 3:] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        data.qpos.reshape(-1, 7)[:, 2] = rng.uniform(-0.1, 1.0, bodies)
        mujoco.mj_kinematics(model, data)
        geom_xpos[t], geom_xmat[t] = data.geom_xpos, data.geom_xmat
        for body in range(1, model.nbody):
            geoms = range(model.body_geomadr[body], model.body_geomadr[body] + model.body_geomnum[body])
            distance[t, body - 1] = min(mujoco.mj_geomDistance(model, data, floor, g, 10.0, None) for g in geoms)
    return TumblingShapes(model, geom_xpos, geom_xmat, distance)


def pytest_configure() -> None:
    """The test process handles Ctrl-C as Python does by default, even where it was started with
    SIGINT ignored, so the processes the tests start inherit the default disposition.

    A shell without job control starts a background command (``.ci/run > log 2>&1 &`` in a script)
    with SIGINT and SIGQUIT ignored (POSIX), pytest-xdist's workers inherit that from the controller,
    and so do the ``pipeline`` runs the tests start: Python then installs no KeyboardInterrupt
    handler, and the Ctrl-C tests' runs ignored their SIGINT and finished with exit 0. A user's
    terminal starts the command with the default, which is what those tests check. Runs in the
    controller before it starts the workers, and in each worker.
    """
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _restore_default_sigint(when: str) -> None:
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        return
    handler = signal.getsignal(signal.SIGINT)
    if handler is not signal.default_int_handler:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        warnings.warn(f"SIGINT handler {handler!r} found {when}; restored", stacklevel=2)


@pytest.fixture(autouse=True)
def _default_sigint(request):
    """Guard: a test, fixture or library that leaves another SIGINT handler in the test process is
    named in a warning, and the next test gets Python's own again (the start-up case, an ignored
    SIGINT inherited from the shell, is :func:`pytest_configure`'s). Nothing in the suite sets one
    today; an in-process run (the inline executor, a Ray driver, a viewer) that did would make the
    Ctrl-C tests' ``pipeline`` runs inherit it.
    """
    _restore_default_sigint(f"before {request.node.nodeid} (left by its fixtures or an earlier test)")
    yield
    _restore_default_sigint(f"after {request.node.nodeid}")
