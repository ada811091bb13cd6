"""Viewer logging speed: a long clip x several robots through rerun's columnar API vs per-frame logging.

A ``--frames``-frame synthetic walk (the embedded corpus generator) and ``--robots`` robots whose
joints follow smooth in-range sines, with their slot and latent-cosine panels, are logged into a
``.rrd`` file:

* ``columnar``: :func:`crossbfm.viewer.recording.log_view` (geometry once, then one
  ``send_columns`` call per entity), end to end including MuJoCo kinematics per frame;
* peer ``per-frame``: the same entities with the naive loop (``set_time`` then ``rr.log`` of every
  body transform, the skeleton and every scalar, frame by frame) on the same precomputed body poses.

Both write to a file so the work is the same (serialisation and I/O included). Target: a
5,000-frame clip x 5 robots logs in seconds.

    python benchmarks/viewer.py [--frames 5000] [--robots g1 h1 t1 op3 berkeley_humanoid] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from crossbfm.datasets.bvh import bvh_to_motion  # noqa: E402
from crossbfm.datasets.synthetic import BEHAVIOURS, SyntheticCorpusConfig, generate_clip  # noqa: E402
from crossbfm.robots import compile_robot  # noqa: E402
from crossbfm.robots.kinematics import body_poses_w  # noqa: E402
from crossbfm.robots.slots import JOINT_SLOTS  # noqa: E402
from crossbfm.rotations import wxyz_to_xyzw  # noqa: E402
from crossbfm.viewer.data import RobotTrack, ViewClip  # noqa: E402

DEFAULT_ROBOTS = ("g1", "h1", "t1", "op3", "berkeley_humanoid")


def synthetic_view(frames: int, robots: tuple[str, ...]) -> ViewClip:
    fps = 30.0
    config = SyntheticCorpusConfig(duration_s=frames / fps * len(BEHAVIOURS), clips_per_behaviour=1, fps=fps)
    human = bvh_to_motion(generate_clip("walk", 1, config, clip="walk1_subject1"), "walk1_subject1").slice_frames(0, frames)
    t = np.arange(human.num_frames) / fps
    tracks = {}
    for robot in robots:
        model = compile_robot(robot)
        qpos = np.tile(model.standing_qpos, (len(t), 1))
        qpos[:, 0] = 1.2 * t
        low, high = model.joint_range_rad[:, 0], model.joint_range_rad[:, 1]
        centre, amplitude = (low + high) / 2, np.where(model.joint_limited, (high - low) * 0.3, 0.5)
        phase = np.arange(len(model.joint_names))
        qpos[:, model.joint_qpos_adr] = centre + amplitude * np.sin(2 * np.pi * 0.5 * t[:, None] + phase)
        slots = np.zeros((len(t), len(JOINT_SLOTS)))
        mapped = model.joint_slot >= 0
        slots[:, model.joint_slot[mapped]] = qpos[:, model.joint_qpos_adr[mapped]] * model.joint_slot_sign[mapped]
        present = np.zeros(len(JOINT_SLOTS), bool)
        present[model.joint_slot[mapped]] = True
        tracks[robot] = RobotTrack(robot, model.config, qpos, slots, present, np.cos(t))
    return ViewClip(human.clip, human, tracks)


def bench_columnar(view: ViewClip, models: dict, folder: Path) -> float:
    import rerun as rr

    from crossbfm.viewer.recording import blueprint, log_view

    start = time.perf_counter()
    rec = rr.RecordingStream("crossbfm_view_bench", recording_id="columnar")
    rec.save(folder / "columnar.rrd", default_blueprint=blueprint(view))
    log_view(rec, view, models)
    rec.flush()
    rec.disconnect()
    return time.perf_counter() - start


def bench_per_frame(view: ViewClip, models: dict, folder: Path) -> dict[str, float]:
    """Seconds of the naive recording: geometry, kinematics (as the columnar path) and the per-frame loop."""
    import rerun as rr

    from crossbfm.viewer.geometry import log_geometry

    rec = rr.RecordingStream("crossbfm_view_bench", recording_id="per_frame")
    rec.save(folder / "per_frame.rrd")
    start = time.perf_counter()
    robots = {}
    for robot in view.robots:
        entities = {b: models[robot].model.body(b).name for b in range(1, models[robot].model.nbody)}
        robots[robot] = (entities, log_geometry(rec, f"/world/{robot}", models[robot].model, entities))
    geometry_s = time.perf_counter() - start
    start = time.perf_counter()
    poses = {robot: body_poses_w(models[robot].model, track.qpos) for robot, track in view.robots.items()}
    kinematics_s = time.perf_counter() - start
    start = time.perf_counter()
    human = view.human
    parents = np.array(human.skeleton.parents[1:])
    for t in range(view.num_frames):
        rec.set_time("frame", sequence=t)
        rec.set_time("time", duration=t / view.fps)
        pos = human.joint_pos_w[t]
        rec.log("/world/human/joints", rr.Points3D(pos))
        rec.log("/world/human/bones", rr.LineStrips3D(np.stack([pos[parents], pos[1:]], axis=1)))
        for robot, (entities, bodies) in robots.items():
            pose = poses[robot]
            for body in bodies:
                rec.log(f"/world/{robot}/{entities[body]}", rr.Transform3D(
                    translation=pose.body_pos_w[t, body - 1], quaternion=rr.Quaternion(xyzw=wxyz_to_xyzw(pose.body_quat_w[t, body - 1]))))
            track = view.robots[robot]
            rec.log(f"/latent_cosine/{robot}", rr.Scalars(track.latent_cosine[t]))
            for s in np.flatnonzero(track.slot_present):
                rec.log(f"/slots/{JOINT_SLOTS[s]}/{robot}", rr.Scalars(track.slot_pos_rad[t, s]))
    rec.flush()
    rec.disconnect()
    loop_s = time.perf_counter() - start
    return {"geometry_s": geometry_s, "kinematics_s": kinematics_s, "loop_s": loop_s, "total_s": geometry_s + kinematics_s + loop_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5000)
    parser.add_argument("--robots", nargs="+", default=list(DEFAULT_ROBOTS))
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    view = synthetic_view(args.frames, tuple(args.robots))
    models = {robot: compile_robot(robot) for robot in view.robots}
    with tempfile.TemporaryDirectory() as tmp:
        columnar_s = bench_columnar(view, models, Path(tmp))
        peer = bench_per_frame(view, models, Path(tmp))
        sizes = {p.stem: p.stat().st_size for p in Path(tmp).glob("*.rrd")}
    shared_s = peer["geometry_s"] + peer["kinematics_s"]
    figures = {
        "frames": view.num_frames,
        "robots": list(view.robots),
        "columnar_total_s": round(columnar_s, 3),
        "per_frame_total_s": round(peer["total_s"], 3),
        "geometry_s": round(peer["geometry_s"], 3),
        "kinematics_s": round(peer["kinematics_s"], 3),
        "columnar_beyond_shared_s": round(columnar_s - shared_s, 3),
        "per_frame_loop_s": round(peer["loop_s"], 3),
        "speedup_total": round(peer["total_s"] / columnar_s, 2),
        "rrd_bytes": sizes,
    }
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{view.num_frames} frames x {len(view.robots)} robots + human -> .rrd "
                  f"(both: geometry {peer['geometry_s']:.2f} s, kinematics {peer['kinematics_s']:.2f} s)")
    for column in ("method", "total s", "beyond geometry+kinematics s", "ratio", ".rrd MB"):
        table.add_column(column)
    table.add_row("columnar send_columns (+ quality panels)", f"{columnar_s:.2f}", f"{columnar_s - shared_s:.2f}",
                  f"{peer['total_s'] / columnar_s:.1f}x faster", f"{sizes['columnar'] / 1e6:.1f}")
    table.add_row("per-frame rr.log loop (peer)", f"{peer['total_s']:.2f}", f"{peer['loop_s']:.2f}", "1.0x",
                  f"{sizes['per_frame'] / 1e6:.1f}")
    Console().print(table)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1) + "\n")


if __name__ == "__main__":
    main()
