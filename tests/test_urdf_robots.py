"""URDF robots: a small URDF humanoid the test writes, compiled, hashed, checked, retargeted, viewed; bad URDFs refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from cli_procs import ForkServer
from urdf_humanoid import HEAD_OBJ, LINKS, MESH, PACKAGE, config_text, urdf_text, write_humanoid

from crossbfm.errors import ConfigError, InputError
from crossbfm.robots import compile_robot, load_robot
from crossbfm.robots.urdf import FREE_JOINT, ROS_PACKAGE_PATH_ENV


@pytest.fixture(autouse=True)
def no_ros_packages(monkeypatch):
    monkeypatch.delenv(ROS_PACKAGE_PATH_ENV, raising=False)


@pytest.fixture(scope="module")
def humanoid(tmp_path_factory):
    return compile_robot(load_robot(write_humanoid(tmp_path_factory.mktemp("urdf_humanoid"))))


@pytest.fixture(scope="module")
def walk():
    """60 frames (2 s) of the synthetic corpus's walk."""
    from crossbfm.datasets.bvh import bvh_to_motion
    from crossbfm.datasets.synthetic import BEHAVIOURS, SyntheticCorpusConfig, generate_clip

    config = SyntheticCorpusConfig(duration_s=2.0 * len(BEHAVIOURS), clips_per_behaviour=1)
    return bvh_to_motion(generate_clip("walk", 1, config), "walk1_subject1")


def test_urdf_compiles_with_its_limits_its_geometry_and_a_free_joint(humanoid):
    import mujoco

    model = humanoid.model
    assert model.joint(0).name == FREE_JOINT and model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert model.jnt_bodyid[0] == humanoid.root_body_id == model.body("pelvis").id
    ranges = {link.joint: (link.lower, link.upper) for link in LINKS}
    assert set(humanoid.joint_names) == set(ranges) and humanoid.joint_limited.all()
    for name, joint_range in zip(humanoid.joint_names, humanoid.joint_range_rad, strict=True):
        assert tuple(joint_range) == pytest.approx(ranges[name]), name
    # the fixed link stays a body (MuJoCo would fuse it), with its package:// mesh as a visual geom
    head = model.body("head_link").id
    (mesh_geom,) = np.flatnonzero(model.geom_bodyid == head)
    assert model.geom_type[mesh_geom] == mujoco.mjtGeom.mjGEOM_MESH and model.geom_group[mesh_geom] == 1
    assert model.mesh_vertnum[model.geom_dataid[mesh_geom]] == 4
    colliding = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    assert colliding.sum() == 1 + 2 * 6 + 1  # pelvis, 6 per side, torso: the URDF's <collision> elements
    assert (model.geom_group[~colliding] == 1).all()  # every <visual> kept, in MuJoCo's visual group
    assert head in humanoid.collision.bodies_without_collision
    assert 0.75 < humanoid.standing_qpos[2] < 0.85  # root height from the feet on the floor


def test_model_hash_covers_the_urdf_and_every_mesh(tmp_path):
    first = load_robot(write_humanoid(tmp_path / "a")).fingerprint()
    assert load_robot(write_humanoid(tmp_path / "b")).fingerprint() == first  # same bytes elsewhere, same hash
    mesh = tmp_path / "b" / "packages" / PACKAGE / MESH
    mesh.write_text(HEAD_OBJ.replace("v 0 0 0.12", "v 0 0 0.13"))
    edited_mesh = load_robot(tmp_path / "b" / "urdf_humanoid.toml").fingerprint()
    assert (
        edited_mesh["config_sha256"] == first["config_sha256"] and edited_mesh["model_sha256"] != first["model_sha256"]
    )
    urdf = tmp_path / "a" / "urdf_humanoid.urdf"
    urdf.write_text(urdf.read_text().replace('upper="2.88"', 'upper="2.8"', 1))
    assert load_robot(tmp_path / "a" / "urdf_humanoid.toml").fingerprint()["model_sha256"] != first["model_sha256"]


def test_mink_and_placo_retarget_it_like_g1(humanoid, walk):
    from crossbfm.retarget.retargeter import retarget_clip

    results = {backend: retarget_clip(walk, humanoid, backend=backend) for backend in ("mink", "placo")}
    for backend, result in results.items():
        metrics = result.metrics
        assert metrics["frames"] == walk.num_frames, backend
        assert metrics["key_body_error_mean_m"] < 0.03 and metrics["key_body_error_foot_mean_m"] < 0.01, (
            backend,
            metrics,
        )
        assert metrics["joint_limit_violations"] == 0, backend
        assert metrics["lowest_point_m"] >= -0.01 and metrics["floating_frames_share"] <= 0.01, (backend, metrics)
    mink, placo = (results[b].motion.joint_pos_rad for b in ("mink", "placo"))
    assert np.mean(np.abs(mink - placo)) < 0.02  # placo, loading the URDF itself, solves the same task
    # the URDF humanoid is G1's kinematics rounded to axis-aligned joints: its motion is G1's
    g1 = retarget_clip(walk, compile_robot("g1"), backend="mink").motion
    order = [g1.joint_names.index(name) for name in results["mink"].motion.joint_names]
    assert np.mean(np.abs(mink - g1.joint_pos_rad[:, order])) < 0.05


def test_robots_check_passes_it_against_g1(tmp_path):
    from crossbfm.robots.check import check_robot

    config = write_humanoid(tmp_path)
    result = check_robot(str(config))
    assert result.failures == ()
    assert sum(s.status == "ok" for s in result.slots) >= 20  # legs, waist yaw, both arms and wrists compared
    assert any("head_link" in warning for warning in result.warnings)


@pytest.mark.slow
def test_robots_check_command_passes_it_and_names_a_missing_mesh(tmp_path):
    config = write_humanoid(tmp_path)
    server = ForkServer(tmp_path / "cli")
    try:
        passed = server.run("robots", "check", str(config))
        assert passed.returncode == 0 and "every checked slot follows G1's conventions" in passed.stdout, passed
        (tmp_path / "packages" / PACKAGE / MESH).unlink()
        missing = server.run("robots", "check", str(config))
    finally:
        server.close()
    assert missing.returncode == 1 and "head_link" in missing.stderr and "head.obj" in missing.stderr, missing


def _bad(tmp_path: Path, **urdf_options) -> Path:
    config = write_humanoid(tmp_path)
    (tmp_path / "urdf_humanoid.urdf").write_text(urdf_text(**urdf_options))
    return config


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (
            {"mesh_filename": "meshes/missing.obj"},
            r"link 'head_link' visual #0: mesh file .*meshes/missing\.obj .*does not exist",
        ),
        ({"joint_limit": False}, r"joint 'left_knee_joint' \(revolute\) has no <limit lower=\.\.\. upper=\.\.\.>"),
        (
            {"mesh_filename": "package://no_such_package/meshes/head.obj"},
            r"link 'head_link' visual #0: mesh 'package://no_such_package/meshes/head\.obj' not found in the package "
            r"folders \(tried: .*packages/no_such_package/meshes/head\.obj\)",
        ),
    ],
    ids=["missing mesh", "joint without limits", "package not found"],
)
def test_bad_urdf_is_refused_naming_file_and_element(tmp_path, options, message):
    config = load_robot(_bad(tmp_path, **options))
    with pytest.raises(InputError, match=message) as refused:
        compile_robot(config)
    text = str(refused.value)
    assert f"robot 'urdf_humanoid' ({config.source})" in text and f"URDF {tmp_path / 'urdf_humanoid.urdf'}" in text


def test_unsupported_joint_wrong_root_and_bad_package_dirs_are_refused(tmp_path):
    config = write_humanoid(tmp_path)
    urdf = tmp_path / "urdf_humanoid.urdf"
    urdf.write_text(
        urdf_text().replace('name="waist_yaw_joint" type="revolute"', 'name="waist_yaw_joint" type="continuous"')
    )
    with pytest.raises(InputError, match=r"joint 'waist_yaw_joint' is continuous; supported joint types"):
        compile_robot(load_robot(config))
    urdf.write_text(urdf_text())
    config.write_text(config_text().replace('root_body = "pelvis"', 'root_body = "torso_link"'))
    with pytest.raises(InputError, match=r"root_body 'torso_link' is not the URDF's root link 'pelvis'"):
        compile_robot(load_robot(config))
    config.write_text(config_text().replace('package_dirs = ["packages"]', 'package_dirs = "packages"'))
    with pytest.raises(ConfigError, match=r"\[model\] package_dirs must be a list of folder paths"):
        load_robot(config)


def test_package_found_on_ros_package_path(tmp_path, monkeypatch):
    config = write_humanoid(tmp_path)
    config.write_text(config_text().replace('package_dirs = ["packages"]', "package_dirs = []"))
    with pytest.raises(InputError, match="no folder given"):
        load_robot(config).fingerprint()
    monkeypatch.setenv(ROS_PACKAGE_PATH_ENV, str(tmp_path / "packages" / PACKAGE))  # the package folder itself
    assert compile_robot(load_robot(config)).model.nmesh == 1


def test_viewer_logs_its_bodies_and_mesh(humanoid, walk, tmp_path):
    import rerun.chunk

    from crossbfm.viewer import show_clip
    from crossbfm.viewer.data import RobotTrack, ViewClip

    qpos = np.repeat(humanoid.standing_qpos[None], walk.num_frames, axis=0)
    view = ViewClip(walk.clip, walk, {humanoid.name: RobotTrack(humanoid.name, humanoid.config, qpos)})
    path = show_clip(view, tmp_path / "urdf.rrd")
    chunks: dict[str, list] = {}
    for chunk in rerun.chunk.RrdReader(path).store().stream():
        chunks.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    root = f"/world/{humanoid.name}"
    (head_geom,) = [e for e in chunks if e.startswith(f"{root}/head_link/geom_")]
    vertices = chunks[head_geom][0].column("Mesh3D:vertex_positions").to_pylist()[0]
    assert len(vertices) == 4  # the OBJ tetrahedron, logged from the package:// mesh
    assert any(e.startswith(f"{root}/left_ankle_roll_link/geom_") for e in chunks)
    assert f"/quality/lowest_point_m/{humanoid.name}" in chunks


@pytest.mark.slow  # importing mjlab: 45 s on the shared 2 cores
def test_tracker_entity_builds_from_the_urdf(tmp_path):
    from mjlab.entity import Entity

    from crossbfm.robots.config import CONFIG_DIR
    from crossbfm.tracker.entity import IMU_ANG_VEL_SENSOR, IMU_LIN_VEL_SENSOR, robot_entity_cfg

    config = write_humanoid(tmp_path)
    g1 = (CONFIG_DIR / "g1.toml").read_text()
    config.write_text(config_text() + g1[g1.index("[actuators]") :])  # G1's motors: the joint names are G1's
    model = Entity(robot_entity_cfg(load_robot(config))).spec.compile()
    assert model.nu == 29 and model.joint(0).name == FREE_JOINT
    assert {model.sensor(i).name for i in range(model.nsensor)} >= {IMU_LIN_VEL_SENSOR, IMU_ANG_VEL_SENSOR}
