"""The rerun viewer on a real tiny store: saved recordings checked with rerun's own readers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from viewer_release_store import OVERRIDES, ROBOTS, small_store

from crossbfm.errors import ConfigError
from crossbfm.paths import console_script


@pytest.fixture(scope="session")
def store(tmp_path_factory):
    return small_store(tmp_path_factory.getbasetemp() / "viewer_release_store")


@pytest.fixture(scope="session")
def recording(store, tmp_path_factory):
    from crossbfm.viewer import load_view_clip, show_clip

    view = load_view_clip(store, clip="walk1_subject1")
    path = show_clip(view, tmp_path_factory.mktemp("rrd") / "walk.rrd")
    return view, path, _read_rrd(path)


def _read_rrd(path: Path) -> dict[str, list]:
    """``{entity: [pyarrow record batch of each chunk]}`` through rerun's RRD reader."""
    import rerun.chunk

    chunks: dict[str, list] = {}
    for chunk in rerun.chunk.RrdReader(path).store().stream():
        chunks.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return chunks


def _column(batches: list, name: str) -> np.ndarray:
    rows = [row for b in batches if name in b.schema.names for row in b.column(name).to_pylist()]
    return np.array(rows, dtype=object if rows and isinstance(rows[0], list) else None)


def test_recording_holds_every_embodiment_panel_and_frame(recording):
    view, path, chunks = recording
    assert set(view.robots) == set(ROBOTS) and view.num_frames == 120
    expected = ["/world/human/joints", "/world/human/bones"]
    for robot in ROBOTS:
        expected += [f"/world/{robot}", f"/quality/lowest_point_m/{robot}", f"/quality/joint_limit_overshoot_rad/{robot}",
                     f"/latent_cosine/{robot}", f"/slots/left_knee/{robot}"]
    assert not [e for e in expected if not any(p == e or p.startswith(e + "/") for p in chunks)]
    assert "/slots/head_yaw/g1" not in chunks  # G1 has no head slots: absent slots are not plotted
    for entity in ("/world/human/joints", "/world/g1/pelvis", "/world/t1/Trunk", "/latent_cosine/t1", "/slots/left_knee/g1"):
        frames = _column(chunks[entity], "frame")
        np.testing.assert_array_equal(np.sort(frames.astype(np.int64)), np.arange(view.num_frames), err_msg=entity)
    import rerun.chunk

    assert len(rerun.chunk.RrdReader(path).blueprints()) == 1  # the side-by-side layout travels with the file
    rerun_cli = console_script("rerun")  # this interpreter's environment, activated or not
    assert rerun_cli.is_file(), f"no rerun console script beside {sys.executable}"
    result = subprocess.run([str(rerun_cli), "rrd", "verify", str(path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]


def test_body_transforms_are_mujoco_forward_kinematics(recording):
    import mujoco

    from crossbfm.robots import compile_robot

    view, _, chunks = recording
    robot = compile_robot("g1")
    model, data = robot.model, mujoco.MjData(robot.model)
    body = "left_ankle_roll_link"
    batches = chunks[f"/world/g1/{body}"]
    frames = _column(batches, "frame").astype(np.int64)
    translations = np.array(_column(batches, "Transform3D:translation").tolist(), dtype=np.float64).reshape(-1, 3)
    quats_xyzw = np.array(_column(batches, "Transform3D:quaternion").tolist(), dtype=np.float64).reshape(-1, 4)
    for t in (0, 57, 119):
        row = int(np.flatnonzero(frames == t)[0])
        data.qpos[:] = view.robots["g1"].qpos[t]
        mujoco.mj_kinematics(model, data)
        body_id = model.body(body).id
        np.testing.assert_allclose(translations[row], data.xpos[body_id], atol=1e-5)
        np.testing.assert_allclose(quats_xyzw[row], np.roll(data.xquat[body_id], -1), atol=1e-5)
    # every geom logged once, static, with its shape
    geoms = [e for e in chunks if e.startswith(f"/world/g1/{body}/geom_")]
    assert geoms and all(len(chunks[g]) == 1 and "frame" not in chunks[g][0].schema.names for g in geoms)
    assert any("Mesh3D:vertex_positions" in chunks[g][0].schema.names for g in geoms)


def test_lowest_point_panel_matches_mujoco_geometry(recording):
    import mujoco

    from crossbfm.robots import compile_robot
    from crossbfm.robots.geometry import CollisionGeometry

    view, _, chunks = recording
    robot = compile_robot("t1")
    data = mujoco.MjData(robot.model)
    batches = chunks["/quality/lowest_point_m/t1"]
    frames = _column(batches, "frame").astype(np.int64)
    values = np.array(_column(batches, "Scalars:scalars").tolist(), dtype=np.float64).reshape(-1)
    geometry = CollisionGeometry(robot.model)
    for t in (0, 80):
        data.qpos[:] = view.robots["t1"].qpos[t]
        mujoco.mj_kinematics(robot.model, data)
        expected = geometry.lowest_point_z(data.geom_xpos[None], data.geom_xmat[None])[0]
        assert values[int(np.flatnonzero(frames == t)[0])] == pytest.approx(expected, abs=1e-6)
    assert np.all(values > -0.05) and np.all(values < 0.1)  # retargeted feet stay near the ground


def test_latent_cosine_panel_is_the_encoder_against_the_labels(recording, store):
    from crossbfm.bfm.labels_io import read_latent_labels
    from crossbfm.datasets.canonical import read_canonical
    from crossbfm.encoder import encode_sequence, load_encoder

    view, _, _ = recording
    encoder, label, align = store.entry("encoder"), store.entry("label"), store.entry("align")
    model = load_encoder(encoder.unit_dir("unified") / "encoder.safetensors")
    z_hat = encode_sequence(model, read_canonical(align.unit_dir("walk1_subject1__t1") / "canonical.mcap"), context_frames=64)
    z_star = read_latent_labels(label.unit_dir("walk1_subject1") / "labels.mcap")
    cosine = np.sum(z_hat * z_star, axis=1) / (np.linalg.norm(z_hat, axis=1) * np.linalg.norm(z_star, axis=1))
    np.testing.assert_allclose(view.robots["t1"].latent_cosine, cosine, atol=1e-5)


def test_cli_saves_the_chosen_robots_only(store, tmp_path):
    from typer.testing import CliRunner

    from crossbfm.pipeline.cli import app

    out = tmp_path / "run.rrd"
    sets = [arg for key, value in OVERRIDES.items() for arg in ("--set", f"{key}={_toml(value)}")]
    result = CliRunner().invoke(app, ["view", "--clip", "run2_subject2", "--robots", "t1,", "--save", str(out), "-w", str(store.workspace), *sets])
    assert result.exit_code == 0, result.output
    chunks = _read_rrd(out)
    assert any(e.startswith("/world/t1/") for e in chunks) and not any(e.startswith("/world/g1") for e in chunks)
    assert len(_column(chunks["/world/human/joints"], "frame")) == 120


def test_a_display_spawns_this_environments_viewer_without_path(store, monkeypatch):
    import rerun

    import crossbfm.viewer
    from crossbfm.viewer import load_view_clip, show_clip

    spawned = []
    monkeypatch.setattr(crossbfm.viewer, "display_available", lambda: True)
    monkeypatch.setattr(rerun, "spawn", lambda **kwargs: spawned.append(kwargs))
    monkeypatch.setenv("PATH", "")  # an environment never activated: nothing found through PATH
    view = load_view_clip(store, clip="walk1_subject1", robots=("g1",))
    assert show_clip(view) is None
    assert [call["executable_path"] for call in spawned] == [str(console_script("rerun"))]
    assert console_script("rerun").is_file()


def test_unknown_clip_and_robot_name_the_valid_choices(store):
    from crossbfm.viewer import load_view_clip

    with pytest.raises(ConfigError, match="walk1_subject1"):
        load_view_clip(store, clip="swim1_subject1")
    with pytest.raises(ConfigError, match=r"\['g1', 't1'\]"):
        load_view_clip(store, clip="walk1_subject1", robots=("h1",))


def test_primitive_geoms_become_rerun_shapes():
    import mujoco

    from crossbfm.viewer.geometry import visual_geoms

    model = mujoco.MjModel.from_xml_string(
        """<mujoco><worldbody><body name="b"><freejoint/>
        <geom type="capsule" size="0.05 0.2" rgba="1 0 0 1"/>
        <geom type="box" size="0.1 0.2 0.3"/>
        <geom type="sphere" size="0.07" group="2"/>
        <geom type="cylinder" size="0.04 0.1"/>
        <geom type="box" size="0.1 0.1 0.1" group="3"/>
        <geom type="sphere" size="0.1" rgba="1 1 1 0"/>
        </body></worldbody></mujoco>"""
    )
    assets = visual_geoms(model)
    kinds = [type(a.archetype).__name__ for a in assets]
    assert kinds == ["Capsules3D", "Boxes3D", "Ellipsoids3D", "Cylinders3D"]  # collision group 3 and invisible left out
    capsule = assets[0].archetype
    assert capsule.lengths.as_arrow_array().to_pylist() == [pytest.approx(0.4)]
    np.testing.assert_allclose(capsule.translations.as_arrow_array().to_pylist(), [[0, 0, -0.2]])  # centred on the geom


def _toml(value) -> str:
    if isinstance(value, tuple):
        return "[" + ", ".join(f'"{v}"' for v in value) + "]"
    return str(value)


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
