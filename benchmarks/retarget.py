"""Retargeting benchmark: frames/s per core and quality, CrossBFM (mink, placo) beside GMR's approach.

    python benchmarks/retarget.py [--robots g1 t1 n1] [--clips ...] [--frames N] [--baseline DIR ...] [--json FILE]

Needs ../shared (LAFAN1 clips, the G1 reference output and the Fourier N1 model; set
``CROSSBFM_SHARED`` elsewhere). Run it alone on the machine, single-threaded BLAS
(``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1``): frames/s are IK frames per CPU second of this
process (``time.process_time``), so they are per core.

The peer, "GMR" (General Motion Retargeting, Ze et al. 2025), is GMR's solver loop rebuilt
here on the same targets: one ``mink.FrameTask`` per body pair, ``mink.solve_ik`` with daqp,
damping 0.5, ``dt`` = the model timestep, configuration limits only, and its two-stage loop per
frame (stage 1: orientations + root position, stage 2: everything), each stage iterating while
the task error drops by more than 1e-3, up to 10 times. Its ground handling is GMR's: one
constant height offset for the clip (the first frame's lowest point on the floor); CrossBFM's
per-frame ground handling is not applied to it, nor CrossBFM's foot targets (sole clearance and
stance-foot lock); it gets the per-bone scaled targets. Joint MAE is against ``g1_reference``
(another retargeter's G1 output), for the clips that have one.

Ablations of CrossBFM's mink run, each changing one thing: ``-per-limb`` (one scale per limb
instead of per bone: elbow / arm-tip error), ``-no-feet`` (no sole clearance, no stance lock: foot
slip), ``-collision`` (mink's collision-avoidance limit on: self-contacts and its cost in frames/s),
``-1-iteration`` (one IK iteration per frame instead of two, mink and placo: speed against quality).

Speed columns: "frames/s" IK frames per CPU-second, "e2e f/s" frames per CPU-second of the whole
``retarget_clip`` call (targets, IK, post-IK pass), "post/IK %" the post-IK pass's CPU time over
the IK's (issue #18's target: <= 15 %), "contacts/IK %" the part of it that is the exact self-contact test
(MuJoCo's ``mj_collision`` on every frame; the pass timed again on the same frames with and without it),
"MuJoCo/IK %" the part of the pass that runs inside MuJoCo's own functions, which no change to the
toolkit's code can take out while the contact counts stay ``mj_collision``'s: ``mj_kinematics`` on
every frame and ``mj_kinematics`` + ``mj_collision`` on the frames the screen leaves, with only the
geoms it leaves colliding (:func:`mujoco_cpu_s`). ``--baseline DIR ...`` times, robot by robot, the toolkit at each ``DIR`` (a checkout from before a change,
its package first on ``PYTHONPATH``) by ``_retarget_baseline.py``, which uses only the APIs every
checkout has (so the filing baseline of issues #14 and #18, a575c5a, runs): the methods with a toolkit
backend and default target settings, at the same IK settings; then runs here on that robot, and prints both speeds
side by side, with the ratio issues #14 and #18's end-to-end targets need over the filing figures
(:data:`ISSUE_TARGETS`); the quality columns are this checkout's only.
Slip (a) is the foot body origin's, (b) the foot's lowest material point's, both while near the
floor (:mod:`crossbfm.retarget.slip`); "toe" is the scaled human toe's on the same terms, and
"toe|heel" rule (b) on the human foot as two points, toe joint and heel (the robot's figure counts
whichever point of its sole is lowest, so this is the like-for-like human figure).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import mink
import numpy as np

from crossbfm.datasets.bvh import load_bvh
from crossbfm.paths import shared_dir
from crossbfm.retarget.base import IKSettings
from crossbfm.retarget.compare import joint_mae_rad, read_reference_csv
from crossbfm.retarget.ground import GroundSettings, analyse_human_ground
from crossbfm.retarget.metrics import FLOATING_M, PENETRATION_M
from crossbfm.retarget.poses import clip_poses
from crossbfm.retarget.retargeter import retarget_clip
from crossbfm.retarget.slip import human_foot_slip_m_s, motion_foot_slip_m_s
from crossbfm.retarget.targets import TargetSettings, human_heel_points_w
from crossbfm.robots import compile_robot
from crossbfm.robots.model import RobotModel
from crossbfm.robots.resolve import robot_spec
from crossbfm.rotations import matrix_to_quat

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _retarget_baseline import warm_contact_loop  # noqa: E402 (this folder's module)

CLIPS = ("dance1_subject1", "walk4_subject1", "fallAndGetUp1_subject1", "obstacles1_subject1")
ROBOTS = ("g1", "t1", "n1")
NO_FEET = TargetSettings(foot_clearance=False, stance_foot_lock=False)
METHODS: dict[str, tuple[str, IKSettings, TargetSettings]] = {
    "crossbfm-mink": ("mink", IKSettings(), TargetSettings()),
    "crossbfm-placo": ("placo", IKSettings(), TargetSettings()),
    "gmr-mink": ("gmr", IKSettings(), NO_FEET),
    "crossbfm-mink-per-limb": ("mink", IKSettings(), TargetSettings(bone_scales="per_limb")),
    "crossbfm-mink-no-feet": ("mink", IKSettings(), NO_FEET),
    "crossbfm-mink-collision": ("mink", IKSettings(self_collision=True), TargetSettings()),
    "crossbfm-mink-1-iteration": ("mink", IKSettings(max_iterations=1), TargetSettings()),
    "crossbfm-placo-1-iteration": ("placo", IKSettings(max_iterations=1), TargetSettings()),
}
"""Method: (backend, IK settings, target settings)."""
WARM_UP_FRAMES = 3
"""Each robot and method first retargets this many frames untimed, and loads the self-contact
loop (:func:`_retarget_baseline.warm_contact_loop`): the one-time imports and caches of a process
(placo, a backend's module, compiled loops) are not counted against the first clip."""
COLUMNS = (
    ("fps", "frames/s", "{:.0f}"),
    ("fps_end_to_end", "e2e f/s", "{:.0f}"),
    ("post_ik_share", "post/IK %", "{:.0f}"),
    ("self_contact_share", "contacts/IK %", "{:.0f}"),
    ("mujoco_share", "MuJoCo/IK %", "{:.0f}"),
    ("key_body_error_mean_m", "key err cm", "{:.1f}"),
    ("key_body_error_elbow_mean_m", "elbow cm", "{:.1f}"),
    ("key_body_error_arm_tip_mean_m", "arm tip cm", "{:.1f}"),
    ("joint_limit_violations", "limit viol", "{:d}"),
    ("lowest_point_m", "lowest cm", "{:.1f}"),
    ("penetration_frames_share", "below -1cm %", "{:.1f}"),
    ("floating_frames_share", "floating %", "{:.1f}"),
    ("foot_slip_body_origin_m_s", "slip a cm/s", "{:.1f}"),
    ("foot_slip_contact_point_m_s", "slip b cm/s", "{:.1f}"),
    ("human_toe_slip_m_s", "toe cm/s", "{:.1f}"),
    ("human_foot_slip_m_s", "toe|heel cm/s", "{:.1f}"),
    ("self_contacts_per_frame", "self-cont/fr", "{:.2f}"),
    ("ik_iterations_mean", "iters/fr", "{:.1f}"),
    ("joint_mae_rad", "MAE ref rad", "{:.3f}"),
)
CM_KEYS = (
    "key_body_error_mean_m", "key_body_error_elbow_mean_m", "key_body_error_arm_tip_mean_m", "lowest_point_m",
    "foot_slip_body_origin_m_s", "foot_slip_contact_point_m_s", "human_toe_slip_m_s", "human_foot_slip_m_s",
)
PERCENT_KEYS = ("penetration_frames_share", "floating_frames_share", "post_ik_share", "self_contact_share", "mujoco_share")


def _with_sites(robot: RobotModel) -> tuple[object, list[tuple[str, str]]]:
    """The robot model with a site on every IK point (mink FrameTask frames), and (frame, type)."""
    spec = robot_spec(robot.config)
    frames = []
    for k, pair in enumerate(robot.config.ik_pairs):
        if np.any(robot.ik_offsets_m[k]):
            spec.body(pair.point.body).add_site(name=f"gmr_point_{k}", pos=robot.ik_offsets_m[k].tolist())
            frames.append((f"gmr_point_{k}", "site"))
        else:
            frames.append((pair.point.body, "body"))
    return spec.compile(), frames


class GMRBackend:
    """GMR's per-frame loop (see the module docstring), on CrossBFM's targets."""

    MAX_ITERATIONS = 10
    ERROR_DROP = 1e-3
    DAMPING = 0.5

    def __init__(self, robot: RobotModel) -> None:
        model, frames = _with_sites(robot)
        self.configuration = mink.Configuration(model)
        self.dt_s = model.opt.timestep
        self.limits = [mink.ConfigurationLimit(model)]
        pairs = robot.config.ik_pairs
        root = [p.point.body == robot.config.root_body for p in pairs]
        self.tasks_all = [
            mink.FrameTask(name, kind, position_cost=p.position_weight, orientation_cost=p.orientation_weight, lm_damping=1.0)
            for (name, kind), p in zip(frames, pairs, strict=True)
        ]
        self.stage1 = [
            mink.FrameTask(name, kind, position_cost=p.position_weight if is_root else 0.0,
                           orientation_cost=p.orientation_weight, lm_damping=1.0)
            for (name, kind), p, is_root in zip(frames, pairs, root, strict=True)
            if p.orientation_weight > 0 or is_root
        ]
        self.stage1_index = [k for k, p in enumerate(pairs) if p.orientation_weight > 0 or root[k]]

    def reset(self, qpos: np.ndarray) -> None:
        self.configuration.update(np.array(qpos, dtype=np.float64))

    def _error(self, tasks) -> float:
        return float(np.linalg.norm(np.concatenate([t.compute_error(self.configuration) for t in tasks])))

    def _stage(self, tasks) -> int:
        def step():
            velocity = mink.solve_ik(self.configuration, tasks, self.dt_s, "daqp", self.DAMPING, limits=self.limits)
            self.configuration.integrate_inplace(velocity, self.dt_s)

        current = self._error(tasks)
        step()
        following = self._error(tasks)
        iterations = 1
        while current - following > self.ERROR_DROP and iterations < self.MAX_ITERATIONS:
            current = following
            step()
            following = self._error(tasks)
            iterations += 1
        return iterations

    def solve(self, pos_w: np.ndarray, rot_w: np.ndarray) -> tuple[np.ndarray, int]:
        for k, task in enumerate(self.tasks_all):
            task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3(matrix_to_quat(rot_w[k])), pos_w[k]))
        for task, k in zip(self.stage1, self.stage1_index, strict=True):
            task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3(matrix_to_quat(rot_w[k])), pos_w[k]))
        used = self._stage(self.stage1) + self._stage(self.tasks_all)
        return self.configuration.q.copy(), used


def _gmr_ground(robot: RobotModel, result) -> dict[str, float]:
    """GMR's ground: one constant offset (first frame's lowest point on the floor), and the slip
    figures on that floor."""
    offset = -result.lowest_before_ground_m[0]
    lowest = result.lowest_before_ground_m + offset
    contact = result.human_foot_contact.any(axis=1)
    slip = motion_foot_slip_m_s(robot, result.motion.qpos, 1.0 / result.motion.fps, lowest_point_m=lowest)
    return {
        "lowest_point_m": float(lowest.min()),
        "penetration_frames_share": float(np.mean(lowest < PENETRATION_M)),
        "floating_frames_share": float(np.mean(contact & (lowest > FLOATING_M))),
        **slip,
    }


def human_foot_slip(human, leg_scale: float) -> float:
    """The human foot's contact-point slip [m/s] (toe joint and heel), scaled to the robot."""
    ground = analyse_human_ground(human, GroundSettings())
    toes = human.joint_pos_w[:, [human.skeleton.index("LeftToe"), human.skeleton.index("RightToe")]]
    points = np.stack([toes, human_heel_points_w(human, ground)], axis=2)  # (T, 2, 2, 3)
    return human_foot_slip_m_s(leg_scale * points, leg_scale * ground.floor_z_m, human.dt_s)


def run_one(method: str, robot: RobotModel, human, reference: np.ndarray | None) -> dict:
    backend, settings, targets = METHODS[method]
    started_cpu = time.process_time()
    if backend == "gmr":
        result = retarget_clip(human, robot, backend=GMRBackend(robot), targets=targets)
        total_cpu = time.process_time() - started_cpu
        metrics = {**result.metrics, **_gmr_ground(robot, result)}
    else:
        result = retarget_clip(human, robot, backend=backend, settings=settings, targets=targets)
        total_cpu = time.process_time() - started_cpu
        metrics = dict(result.metrics)
    ik_cpu = result.timings_s["ik_cpu_s"]
    metrics["human_foot_slip_m_s"] = human_foot_slip(human, metrics["scale_leg"])
    metrics["fps"] = human.num_frames / ik_cpu
    metrics["fps_wall"] = human.num_frames / result.timings_s["ik_s"]
    metrics["fps_end_to_end"] = human.num_frames / total_cpu
    # CPU time of the post-IK pass (absent from checkouts that did not time it) and of all but the IK, over the IK's
    metrics["post_ik_share"] = result.timings_s.get("post_ik_cpu_s", float("nan")) / ik_cpu
    metrics["non_ik_share"] = (total_cpu - ik_cpu) / ik_cpu
    metrics["self_contact_share"] = self_contact_cpu_s(robot, result.motion.qpos) / ik_cpu
    metrics["mujoco_share"] = mujoco_cpu_s(robot, result.motion.qpos) / ik_cpu
    if reference is not None:
        metrics["joint_mae_rad"] = joint_mae_rad(result.motion.joint_pos_rad, reference[:, 7:])
    return metrics


def self_contact_cpu_s(robot: RobotModel, qpos: np.ndarray) -> float:
    """CPU time [s] of the post-IK pass's self-contact test (the separating-plane screen, then
    ``mj_collision`` on the frames it cannot prove free) on
    ``qpos`` ``(T, nq)``: the pass's poses timed again with and without it (the ground shift moves
    the whole robot, so its self-contacts are those of the pass)."""
    started = time.process_time()
    clip_poses(robot, qpos, self_contacts=False)
    middle = time.process_time()
    clip_poses(robot, qpos, self_contacts=True)
    return max(0.0, (time.process_time() - middle) - (middle - started))


def mujoco_cpu_s(robot: RobotModel, qpos: np.ndarray) -> float:
    """CPU time [s] of MuJoCo's computations in the post-IK pass on ``qpos`` ``(T, nq)``, run again
    alone on the robot's measuring model: the kinematics of every frame (compiled, or
    ``mj_kinematics`` with its poses copied out: :func:`~crossbfm.retarget.poses.measured_poses`)
    and, on the frames the separation screen leaves, ``mj_kinematics`` + ``mj_collision`` with the
    geoms it leaves."""
    import mujoco

    from crossbfm.retarget.poses import measured_poses, self_contact_counts

    data = mujoco.MjData(robot.measuring.model)
    started = time.process_time()
    poses = measured_poses(robot, data, qpos)
    kinematics = time.process_time() - started
    screen = robot.measuring.separation
    unproven = screen.unproven_geoms(poses.geom_xpos, poses.geom_xmat) if screen is not None else None
    started = time.process_time()
    self_contact_counts(robot, data, qpos, unproven)
    return kinematics + time.process_time() - started


def _mean(rows: list[dict], key: str) -> float | None:
    values = [r[key] for r in rows if key in r]
    if not values:
        return None
    if key == "lowest_point_m":
        return min(values)
    if key in ("joint_limit_violations",):
        return int(sum(values))
    if key in ("fps", "fps_wall", "fps_end_to_end"):  # frames over time, summed
        return sum(r["frames"] for r in rows) / sum(r["frames"] / r[key] for r in rows)
    if key in ("post_ik_share", "self_contact_share", "mujoco_share", "non_ik_share"):  # time over IK time, both summed
        return sum(r[key] * r["frames"] / r["fps"] for r in rows) / sum(r["frames"] / r["fps"] for r in rows)
    if key == "key_body_error_max_m":
        return max(values)
    return sum(r[key] * r["frames"] for r in rows if key in r) / sum(r["frames"] for r in rows if key in r)


def _cell(key: str, fmt: str, value) -> str:
    if value is None:
        return "-"
    if value != value:  # NaN: a baseline checkout that does not time this
        return "n/a"
    if key in CM_KEYS:
        value = 100 * value
    if key in PERCENT_KEYS:
        value = 100 * value
    return fmt.format(value)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS))
    parser.add_argument("--clips", nargs="+", default=list(CLIPS))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--frames", type=int, default=0, help="first N frames of each clip (0: whole clips)")
    parser.add_argument("--json", type=Path, help="also write every figure to this file")
    parser.add_argument(
        "--baseline", type=Path, nargs="+", default=[],
        help="checkouts of the toolkit from before a change (e.g. main and the filing baseline a575c5a): robot by "
        "robot, first time each (same clips, IK settings), then this one, and print the speeds side by side",
    )
    args = parser.parse_args(argv)
    baselines: dict[str, dict] = {}

    shared = shared_dir()
    import os

    os.environ.setdefault("CROSSBFM_ROBOT_PATH", str(shared / "menagerie"))
    humans = {}
    for clip in args.clips:
        human = load_bvh(shared / "data" / "lafan1" / f"{clip}.bvh")
        humans[clip] = human.slice_frames(0, args.frames) if args.frames else human
    results: dict[str, dict[str, dict[str, dict]]] = {}
    for robot_name in args.robots:
        # each baseline just before this checkout on the same robot: the machine's drift within a run
        # (up to 1.5x on the 2-core machine) falls less between the two than with every baseline first
        for checkout in args.baseline:
            _merge_baseline(baselines.setdefault(str(checkout), {}), _run_baseline(checkout, args, robot_name))
        robot = compile_robot(robot_name)
        warm_up = next(iter(humans.values())).slice_frames(0, WARM_UP_FRAMES)
        for method in args.methods:
            run_one(method, robot, warm_up, None)
        warm_contact_loop(robot)
        for clip, human in humans.items():
            ref_path = shared / "data" / "g1_reference" / f"{clip}.csv"
            reference = read_reference_csv(ref_path, robot.model.nq) if robot_name == "g1" and ref_path.is_file() else None
            for method in args.methods:
                started = time.perf_counter()
                metrics = run_one(method, robot, human, reference)
                results.setdefault(robot_name, {}).setdefault(method, {})[clip] = metrics
                print(f"  {robot_name:4s} {method:15s} {clip:24s} {metrics['fps']:7.0f} frames/s  "
                      f"({time.perf_counter() - started:.1f} s)", file=sys.stderr, flush=True)

    header = ["robot", "method"] + [title for _, title, _ in COLUMNS]
    lines = [header]
    summary = {}
    for robot_name, per_method in results.items():
        for method, per_clip in per_method.items():
            rows = list(per_clip.values())
            agg = {key: _mean(rows, key) for key, _, _ in COLUMNS}
            agg.update({k: _mean(rows, k) for k in ("fps_wall", "fps_end_to_end", "non_ik_share")})
            summary.setdefault(robot_name, {})[method] = agg
            lines.append([robot_name, method] + [_cell(k, f, agg[k]) for k, _, f in COLUMNS])
        peer = summary[robot_name].get("gmr-mink")
        ours = summary[robot_name].get("crossbfm-mink")
        if peer and ours:
            slip_ratio = ours["foot_slip_contact_point_m_s"] / max(peer["foot_slip_contact_point_m_s"], 1e-9)
            toe_ratio = ours["foot_slip_contact_point_m_s"] / max(ours["human_toe_slip_m_s"], 1e-9)
            foot_ratio = ours["foot_slip_contact_point_m_s"] / max(ours["human_foot_slip_m_s"], 1e-9)
            lines.append([robot_name, "mink / gmr", f"{ours['fps'] / peer['fps']:.1f}x",
                          f"{ours['fps_end_to_end'] / peer['fps_end_to_end']:.1f}x"] + [""] * 10
                         + [f"{slip_ratio:.2f}x", f"{toe_ratio:.2f}x toe", f"{foot_ratio:.2f}x toe|heel"]
                         + [""] * (len(COLUMNS) - 15))
    widths = [max(len(row[i]) for row in lines) for i in range(len(header))]
    for row in lines:
        print("  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)))
    print(f"\nclips: {', '.join(args.clips)}; frames per clip: {args.frames or 'all'}; "
          f"frames/s = IK frames per CPU-second of one process")
    for checkout, baseline in baselines.items():
        _print_against_baseline(baseline, summary, checkout)
    if args.json:
        args.json.write_text(json.dumps({"clips": args.clips, "frames": args.frames, "summary": summary,
                                         "baselines": baselines, "per_clip": results}, indent=1, sort_keys=True) + "\n")
    return 0


FILING_COMMIT = "a575c5a"
"""The commit issues #14 and #18 were filed against: their targets are judged against it."""
ISSUE_TARGETS = {
    ("g1", "crossbfm-mink"): ("#14", 1000, 1137),
    ("g1", "crossbfm-placo"): ("#18", 5000, 3114),
}
"""(robot, method): (issue, end-to-end target [frames/CPU-s], the figure at filing on the issue's
machine). With ``--baseline`` at :data:`FILING_COMMIT` the target is met where the e2e ratio to the
baseline in the same run reaches target / figure at filing (the machines differ in speed)."""


def _run_baseline(checkout: Path, args: argparse.Namespace, robot_name: str) -> dict:
    """Speed of ``checkout``'s toolkit (its package first on the path) on robot ``robot_name`` and
    the same clips, by ``_retarget_baseline.py``: the methods with a toolkit backend and default
    target settings, each with its IK settings that differ from this checkout's defaults."""
    import dataclasses
    import os
    import subprocess
    import tempfile

    defaults = IKSettings()
    methods, not_run = {}, {}
    for method in args.methods:
        backend, settings, targets = METHODS[method]
        if backend == "gmr":
            not_run[method] = "the peer is this script's own loop"
        elif targets != TargetSettings():
            not_run[method] = "needs target settings"
        else:
            changed = {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)
                       if getattr(settings, f.name) != getattr(defaults, f.name)}
            methods[method] = {"backend": backend, "ik_settings": changed}
    spec = {"robots": [robot_name], "clips": args.clips, "frames": args.frames, "methods": methods}
    with tempfile.TemporaryDirectory() as folder:
        spec_path, out = Path(folder) / "spec.json", Path(folder) / "baseline.json"
        spec_path.write_text(json.dumps(spec))
        env = {**os.environ, "PYTHONPATH": str(checkout.resolve())}
        script = Path(__file__).resolve().with_name("_retarget_baseline.py")
        subprocess.run([sys.executable, str(script), str(spec_path), str(out)], env=env, check=True, stdout=subprocess.DEVNULL)
        baseline = json.loads(out.read_text())
    baseline["not_run"].update(not_run)
    commit = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True, text=True)
    baseline["commit"] = commit.stdout.strip() if commit.returncode == 0 else "unknown"
    return baseline


def _merge_baseline(into: dict, robot_baseline: dict) -> None:
    """Add one robot's :func:`_run_baseline` result to a checkout's (``summary`` per robot, ``not_run``, ``commit``)."""
    into.setdefault("summary", {}).update(robot_baseline["summary"])
    into.setdefault("not_run", {}).update(robot_baseline["not_run"])
    into["commit"] = robot_baseline["commit"]


def _print_against_baseline(baseline: dict, summary: dict, checkout: str) -> None:
    filing = baseline["commit"].startswith(FILING_COMMIT)
    print(f"\nbefore = {checkout} ({baseline['commit'][:7]}{', the filing baseline' if filing else ''}), after = this "
          "checkout (same clips, robots and IK settings, before first); n/a: not run on the baseline")
    rows = [["robot", "method", "IK f/s before", "after", "ratio", "e2e f/s before", "after", "ratio",
             "non-IK/IK % before", "after", "post-IK/IK % before", "after", "issue target (e2e)"]]
    for robot_name, per_method in summary.items():
        for method, after in per_method.items():
            before = baseline["summary"].get(robot_name, {}).get(method)
            issue = ISSUE_TARGETS.get((robot_name, method)) if filing else None
            target = ""
            if issue is not None:
                needed = issue[1] / issue[2]
                target = f"{issue[0]} {issue[1]:,} vs {issue[2]:,} at filing: needs >= {needed:.2f}x"
                if before is not None:
                    met = after["fps_end_to_end"] / before["fps_end_to_end"] >= needed
                    target += " (met)" if met else " (NOT met)"
            if before is None:
                reason = baseline["not_run"].get(method, "not run")
                rows.append([robot_name, method, "n/a", f"{after['fps']:.0f}", "", "n/a", f"{after['fps_end_to_end']:.0f}", "",
                             "n/a", f"{100 * after['non_ik_share']:.0f}", "n/a",
                             _cell("post_ik_share", "{:.0f}", after.get("post_ik_share")), target or reason])
                continue
            rows.append([robot_name, method, f"{before['fps']:.0f}", f"{after['fps']:.0f}", f"{after['fps'] / before['fps']:.2f}x",
                         f"{before['fps_end_to_end']:.0f}", f"{after['fps_end_to_end']:.0f}",
                         f"{after['fps_end_to_end'] / before['fps_end_to_end']:.2f}x",
                         f"{100 * before['non_ik_share']:.0f}", f"{100 * after['non_ik_share']:.0f}",
                         _cell("post_ik_share", "{:.0f}", before.get("post_ik_share")),
                         _cell("post_ik_share", "{:.0f}", after.get("post_ik_share")), target])
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)))


if __name__ == "__main__":
    raise SystemExit(main())
