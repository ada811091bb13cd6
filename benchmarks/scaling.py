"""How the cost of ingest -> retarget -> align -> label grows, local pool against Ray, in one run.

Each point is a fresh ``pipeline run --until label`` process on the synthetic corpus (a new
workspace, so every unit is built), once with the local process pool and once with
``--executor ray`` (a local Ray cluster of ``--jobs`` CPUs that the run starts and stops), at

* corpus size 1x, 2x, 4x, 8x: ``k`` clips per behaviour of the same length (``k x --base-duration``
  seconds of synthetic motion, of which the walk and run clips are kept: 2k clips), one robot (g1);
* robot count 1, 2, 4 (g1, t1, h1, op3) at 1x.

Measured per point: wall time of the process, peak RSS of the largest single process of its tree
(the driver or one worker, sampled every 0.1 s with psutil; it must stay flat as the corpus grows,
because units stream their inputs), the units built and the sum of their own seconds (from the
manifests), and the 1-minute load average before and after. Then, per executor and per sweep
(corpus size at one robot, robot count at 1x), a least-squares fit ``wall = fixed + per_unit x
units`` (with its R^2, i.e. whether growth is linear), Ray's per-unit overhead (its slope minus the
local one) and fixed overhead (cluster start-up), and the on-paper projection of a
``--project-frames`` x ``--project-robots`` corpus on N nodes of ``--node-cores`` cores from the
measured unit seconds per frame of each stage.

    python benchmarks/scaling.py [--base-duration 40] [--jobs 2] [--budget-min 30] [--json FILE]

The JSON is rewritten after every point, and ``--budget-min`` starts no new point once that many
minutes have passed (the points left out are listed), so a run cut short still reports what it
measured.

At the default 1x (2 clips of 133 frames; 8x: 16 clips, 2128 frames) a point takes minutes on an
idle 2-core machine; the stage default corpus is 630 s of all behaviours.

Measured (issue 16) on the shared 2-core machine, ``--base-duration 20 --fb-steps 10``: with
``--multiples 1 4 8 --robot-counts 1`` (load average 3.7-7.1) local 74.7 s + 1.05 s/unit (R^2 0.95),
Ray 46.3 s + 1.06 s/unit (R^2 0.99): linear, Ray's per-unit overhead +0.014 s, Ray 0.66-0.80x the local
wall time; local per-process peak RSS flat (1031 -> 1038 MB over 8x). The 2- and 4-robot points
(``--multiples 1 4 --robot-counts 2 4``, load falling 12.5 -> 4.6) left the robot-count fit unresolved
(README, Beyond one machine).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = ("g1", "t1", "h1", "op3")  # g1 first: label reads the G1 clips
STAGES = ("ingest", "retarget", "align", "label")
PER_ROBOT = ("retarget", "align")  # stages with a unit per clip x robot
BEHAVIOURS = ("walk*", "run*")  # of the synthetic corpus's behaviours, these two clips families are kept
FPS_HZ = 30.0


# label does not read align: two runs (--until align, then --until label) in one driver process,
# which joins one Ray cluster for both (the executor leaves a cluster it did not start alone)
DRIVER = """
import json, sys
import crossbfm.pipeline as pipeline
workspace, executor, jobs, overrides = sys.argv[1], sys.argv[2], int(sys.argv[3]), json.loads(sys.argv[4])
if executor == "ray":
    import ray
    ray.init(num_cpus=jobs, include_dashboard=False, logging_level="WARNING")
for until in ("align", "label"):
    pipeline.run(until=until, workspace=workspace, overrides=overrides, jobs=jobs, executor=executor)
"""


def _peak_rss_mb(proc: subprocess.Popen, stop: threading.Event, out: list[float]) -> None:
    """Largest RSS [MB] of any single process in ``proc``'s tree until ``stop``."""
    root = psutil.Process(proc.pid)
    peak = 0
    while not stop.is_set():
        try:
            tree = [root, *root.children(recursive=True)]
        except psutil.NoSuchProcess:
            break
        for member in tree:
            try:
                peak = max(peak, member.memory_info().rss)
            except psutil.NoSuchProcess:
                continue
        stop.wait(0.1)
    out.append(peak / 1e6)


def run_point(
    executor: str, multiple: int, base_duration_s: float, robots: tuple[str, ...], jobs: int, fb_steps: int
) -> dict:
    """One fresh run: ``multiple`` clips per behaviour of the same length (so units grow with the corpus)."""
    with tempfile.TemporaryDirectory(prefix="scaling-") as workspace:
        overrides = {
            "ingest.duration_s": base_duration_s * multiple,
            "ingest.clips_per_behaviour": multiple,
            "ingest.clips": BEHAVIOURS,
            "retarget.robots": robots,
            "label.fb_steps": fb_steps,
        }
        cmd = [sys.executable, "-c", DRIVER, workspace, executor, str(jobs), json.dumps(overrides)]
        load_before = os.getloadavg()[0]
        env = {k: v for k, v in os.environ.items() if k != "CROSSBFM_ROBOT_PATH"}  # the embedded robots only
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        stop, peak = threading.Event(), []
        sampler = threading.Thread(target=_peak_rss_mb, args=(proc, stop, peak))
        sampler.start()
        _, err = proc.communicate()
        wall = time.perf_counter() - start
        stop.set()
        sampler.join()
        if proc.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{err[-3000:]}")
        manifests = {
            m["stage"]: m for m in (json.loads(p.read_text()) for p in Path(workspace).glob("store/*/*/manifest.json"))
        }
    frames = manifests["ingest"]["metrics"]["frames"]
    unit_seconds = {s: sum(manifests[s]["run"]["unit_seconds"].values()) for s in STAGES}
    return {
        "executor": executor,
        "multiple": multiple,
        "robots": len(robots),
        "frames": frames,
        "units": sum(manifests[s]["run"]["units_built"] for s in STAGES),
        "wall_s": wall,
        "unit_s": sum(unit_seconds.values()),
        "stage_unit_s": unit_seconds,
        "peak_rss_mb": peak[0],
        "load_average_1min": [load_before, os.getloadavg()[0]],
    }


def fit(points: list[dict]) -> dict:
    """``wall = fixed + per_unit x units`` by least squares, with R^2."""
    units = np.array([p["units"] for p in points], float)
    wall = np.array([p["wall_s"] for p in points], float)
    slope, intercept = np.polyfit(units, wall, 1)
    residual = wall - (intercept + slope * units)
    r2 = 1.0 - float(residual @ residual) / float(((wall - wall.mean()) ** 2).sum())
    return {"fixed_s": float(intercept), "per_unit_s": float(slope), "r2": r2}


def project(points: list[dict], frames: float, robots: int, node_cores: int, per_unit_overhead_s: float) -> dict:
    """Core-seconds of a ``frames`` x ``robots`` corpus from the measured unit seconds per frame
    (ingest and label per frame, retarget and align per frame x robot; the least of all points,
    i.e. the one least inflated by worker start-up and imports), on 1..64 nodes."""

    def per(stage: str, point: dict) -> float:
        return point["stage_unit_s"][stage] / (point["frames"] * (point["robots"] if stage in PER_ROBOT else 1))

    per_frame = {stage: min(per(stage, p) for p in points) for stage in STAGES}
    core_s = sum(per_frame[s] * frames * (robots if s in PER_ROBOT else 1) for s in STAGES)
    clips = frames / (FPS_HZ * 60.0)  # LAFAN1-like clips of about a minute
    units = clips * (2 + 2 * robots)  # ingest + label per clip, retarget + align per clip x robot
    nodes = {n: (core_s + units * per_unit_overhead_s) / (n * node_cores) for n in (1, 4, 16, 64)}
    return {
        "core_s_per_frame": per_frame,
        "core_hours": core_s / 3600.0,
        "units": units,
        "wall_h_on_nodes": {n: s / 3600 for n, s in nodes.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--base-duration",
        type=float,
        default=40.0,
        help="synthetic corpus length at 1x [s] (all behaviours; stage default 630)",
    )
    parser.add_argument("--multiples", type=int, nargs="+", default=[1, 2, 4, 8], help="corpus sizes (x the 1x)")
    parser.add_argument("--robot-counts", type=int, nargs="+", default=[1, 2, 4], choices=[1, 2, 3, 4])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--fb-steps", type=int, default=50, help="label stage FB pre-training steps (a fixed cost)")
    parser.add_argument("--project-frames", type=float, default=4e6)
    parser.add_argument("--project-robots", type=int, default=10)
    parser.add_argument("--node-cores", type=int, default=32)
    parser.add_argument("--budget-min", type=float, help="start no new point after this many minutes")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if len(set(args.multiples)) < 2:
        parser.error("--multiples needs at least two corpus sizes for the fit")

    grid = [(m, (ROBOTS[0],)) for m in args.multiples] + [(1, ROBOTS[:n]) for n in args.robot_counts if n > 1]
    points: list[dict] = []
    missing: list[str] = []
    report: dict = {"args": {k: str(v) for k, v in vars(args).items()}, "points": points, "missing": missing}
    start = time.perf_counter()
    for multiple, robots in grid:
        if args.budget_min is not None and time.perf_counter() - start > 60 * args.budget_min:
            missing.append(f"{multiple}x corpus with {len(robots)} robot(s)")
            continue
        for executor in ("local", "ray"):  # interleaved, so drifting machine load hits both alike
            point = run_point(executor, multiple, args.base_duration, robots, args.jobs, args.fb_steps)
            points.append(point)
            print(f"  {json.dumps(point)}", file=sys.stderr, flush=True)  # each point as it comes
            if args.json:
                args.json.write_text(json.dumps(report, indent=1))

    print(
        "| corpus | robots | frames | units | local wall [s] | ray wall [s] | ray / local "
        "| local peak RSS [MB] | ray peak RSS [MB] | load avg (1 min) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for local, ray in zip(points[::2], points[1::2], strict=True):
        loads = local["load_average_1min"] + ray["load_average_1min"]
        print(
            f"| {local['multiple']}x | {local['robots']} | {local['frames']} | {local['units']} | "
            f"{local['wall_s']:.1f} | {ray['wall_s']:.1f} | {ray['wall_s'] / local['wall_s']:.2f} | "
            f"{local['peak_rss_mb']:.0f} | {ray['peak_rss_mb']:.0f} | {min(loads):.1f}-{max(loads):.1f} |"
        )
    if missing:
        print(f"\npoints not run (--budget-min {args.budget_min}): {', '.join(missing)}")
    sweeps = {
        "corpus": [p for p in points if p["robots"] == 1],
        "robots": [p for p in points if p["multiple"] == 1],
    }
    report["fits"], report["ray_overhead"] = {}, {}
    print()
    for sweep, members in sweeps.items():
        if len({p["units"] for p in members}) < 2:
            print(f"{sweep} sweep: fewer than two sizes measured, no fit")
            continue
        fits = {e: fit([p for p in members if p["executor"] == e]) for e in ("local", "ray")}
        overhead = {
            "per_unit_s": fits["ray"]["per_unit_s"] - fits["local"]["per_unit_s"],
            "fixed_s": fits["ray"]["fixed_s"] - fits["local"]["fixed_s"],
        }
        report["fits"][sweep], report["ray_overhead"][sweep] = fits, overhead
        for executor, f in fits.items():
            print(
                f"{sweep} sweep, {executor}: wall = {f['fixed_s']:.1f} s + {f['per_unit_s']:.3f} s x units "
                f"(R^2 {f['r2']:.3f})"
            )
        print(
            f"{sweep} sweep, ray overhead: {overhead['per_unit_s']:+.3f} s per unit, {overhead['fixed_s']:+.1f} s fixed"
        )
    per_unit_overhead = max([o["per_unit_s"] for o in report["ray_overhead"].values()] + [0.0])
    projection = project(points, args.project_frames, args.project_robots, args.node_cores, per_unit_overhead)
    report["projection"] = projection
    print(
        f"projection {args.project_frames:.0f} frames x {args.project_robots} robots: {projection['core_hours']:.1f} core-hours, "
        f"{projection['units']:.0f} units; wall on N nodes of {args.node_cores} cores: "
        + ", ".join(f"{n}: {h:.2f} h" for n, h in projection["wall_h_on_nodes"].items())
    )
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
