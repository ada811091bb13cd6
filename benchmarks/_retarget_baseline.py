"""The speed half of ``retarget.py``, by the APIs every checkout of the toolkit has, so that
``retarget.py --baseline DIR`` can time an older checkout (e.g. a575c5a, the code issues #14 and
#18 were filed against, which has no foot-slip metrics, target settings or self-collision option).

    PYTHONPATH=DIR python benchmarks/_retarget_baseline.py SPEC.json OUT.json

``SPEC.json``: ``{"robots": [...], "clips": [...], "frames": N, "methods": {name: {"backend": "mink",
"ik_settings": {field: value}}}}`` (the IK settings that differ from the defaults of the checkout
that wrote it). ``OUT.json``: ``{"summary": {robot: {method: {...}}}, "not_run": {method: reason}}``
with frames/s measured as in ``retarget.py`` (after the same untimed warm-up): IK frames per CPU-second (``timings_s["ik_cpu_s"]``),
end to end per CPU-second of the ``retarget_clip`` call, the non-IK share of the IK's time, and the
post-IK pass's share (NaN where the checkout does not time that pass).
A method whose settings this checkout lacks is left out, with the reason.

Not a benchmark itself: ``retarget.py`` runs it, with the baseline's package first on the path.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from crossbfm.datasets.bvh import load_bvh
from crossbfm.paths import shared_dir
from crossbfm.retarget.base import IKSettings
from crossbfm.retarget.retargeter import retarget_clip
from crossbfm.robots import compile_robot

WARM_UP_FRAMES = 3
"""retarget.py's: frames retargeted untimed per robot and method first."""


def warm_contact_loop(robot) -> None:
    """Load the post-IK pass's compiled self-contact loop (numba, from its on-disk cache) untimed,
    with one ``mj_collision`` of the model's reference pose. The warm-up frames have no self-contact,
    so without this the first clip that has one paid the load (about 9 ms on G1, 0.5 µs a frame
    over the benchmark's four clips): a once-a-process cost, like the imports the warm-up keeps
    out. Checkouts from before that loop (e.g. a575c5a) have nothing to load."""
    try:
        from crossbfm.robots.mujoco_frames import contact_counts
    except ImportError:
        return
    import mujoco
    import numpy as np

    model = robot.model
    contact_counts(model, mujoco.MjData(model), model.qpos0[None], np.zeros(1, np.int64), np.ones((1, model.ngeom), np.bool_))


def main(spec_path: str, out_path: str) -> int:
    spec = json.loads(Path(spec_path).read_text())
    shared = shared_dir()
    os.environ.setdefault("CROSSBFM_ROBOT_PATH", str(shared / "menagerie"))
    settings, not_run = {}, {}
    for method, how in spec["methods"].items():
        try:
            settings[method] = IKSettings(**how["ik_settings"])
        except TypeError as exc:
            not_run[method] = f"IK settings {how['ik_settings']} not in this checkout ({exc})"
    humans = []
    for clip in spec["clips"]:
        human = load_bvh(shared / "data" / "lafan1" / f"{clip}.bvh")
        humans.append(human.slice_frames(0, spec["frames"]) if spec["frames"] else human)
    summary: dict[str, dict[str, dict]] = {}
    for robot_name in spec["robots"]:
        robot = compile_robot(robot_name)
        warm_contact_loop(robot)  # once a robot, as in retarget.py: it does not depend on the method
        for method, ik_settings in settings.items():
            # untimed, as in retarget.py: the process's one-time imports and caches
            retarget_clip(humans[0].slice_frames(0, WARM_UP_FRAMES), robot, backend=spec["methods"][method]["backend"], settings=ik_settings)
            frames = ik_cpu_s = total_cpu_s = post_ik_cpu_s = 0.0
            for human in humans:
                started_cpu = time.process_time()
                result = retarget_clip(human, robot, backend=spec["methods"][method]["backend"], settings=ik_settings)
                total_cpu_s += time.process_time() - started_cpu
                ik_cpu_s += result.timings_s["ik_cpu_s"]
                post_ik_cpu_s += result.timings_s.get("post_ik_cpu_s", float("nan"))  # NaN where the checkout does not time the pass
                frames += human.num_frames
            summary.setdefault(robot_name, {})[method] = {
                "fps": frames / ik_cpu_s,
                "fps_end_to_end": frames / total_cpu_s,
                "non_ik_share": (total_cpu_s - ik_cpu_s) / ik_cpu_s,
                "post_ik_share": post_ik_cpu_s / ik_cpu_s,
            }
            print(f"  baseline {robot_name:4s} {method:26s} {frames / ik_cpu_s:7.0f} frames/s", file=sys.stderr, flush=True)
    Path(out_path).write_text(json.dumps({"summary": summary, "not_run": not_run}, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(*sys.argv[1:]))
