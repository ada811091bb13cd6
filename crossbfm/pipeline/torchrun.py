"""A unit trained data-parallel: its stage's ``run_unit`` in every process of a ``torchrun`` group.

A stage whose :meth:`~crossbfm.pipeline.stage.Stage.processes` is ``N > 1`` under its parameters
(the encoder's and flow's ``processes``) has each unit run by :func:`run_unit_data_parallel`:
``python -m torch.distributed.run --standalone --nproc-per-node N -m crossbfm.pipeline.torchrun JOB``
on the machine the unit was given (by the local pool, inline, or as a Ray task). Every rank loads
the same pickled job (stage, context, unit) that the driver planned, so all ranks agree on the
plan, and runs ``run_unit``; its training joins the process group (:mod:`crossbfm.distributed`) and
trains one model. Rank 0 writes into the unit's temp folder and hands back its metrics; the other
ranks write into throwaway folders. Only the driver's :func:`~crossbfm.pipeline.executor.execute_unit`
touches the store: it hashes rank 0's folder and publishes it like any unit (atomic, once), so the
stages before and after run once, and a fixed ``N`` gives the same bytes on every run.
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import traceback
from pathlib import Path
from typing import Any

import crossbfm
from crossbfm.errors import CrossBFMError
from crossbfm.pipeline.stage import StageContext, UnitSpec

JOB_FILE, METRICS_FILE = "job.pickle", "metrics.json"
STOP_GRACE_S = 10.0  # after SIGTERM, torchrun stops its workers; then it is killed


class RankFailed(CrossBFMError):
    """A rank's ``run_unit`` raised one of the toolkit's errors (its message is kept)."""


def run_unit_data_parallel(
    stage_path: str, context: StageContext, unit: UnitSpec, out_dir: Path, job_dir: Path, processes: int
) -> dict[str, Any]:
    """Run ``unit`` in ``processes`` torchrun processes; rank 0 writes ``out_dir``; its metrics.

    ``job_dir`` (an empty folder the caller removes) holds the job and the ranks' reports.
    A rank's toolkit error is raised as :class:`RankFailed`; a crash as ``RuntimeError``.
    """
    with open(job_dir / JOB_FILE, "wb") as job:
        pickle.dump((stage_path, context, unit, out_dir), job)
    package_root = str(Path(crossbfm.__file__).resolve().parents[1])  # the ranks import this crossbfm
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")]))}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}"]
    command += ["-m", __name__, str(job_dir)]
    launcher = subprocess.Popen(command, env=env)
    try:
        code = launcher.wait()
    except BaseException:  # Ctrl-C, or the pool stopping this unit: take the ranks down with it
        launcher.send_signal(signal.SIGTERM)
        try:
            launcher.wait(STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            launcher.kill()
        raise
    reports = sorted(job_dir.glob("error-rank*.json"))
    failures = [json.loads(path.read_text()) for path in reports]
    if any(f["toolkit_error"] for f in failures):
        first = next(f for f in failures if f["toolkit_error"])
        raise RankFailed(f"rank {first['rank']} of {processes}: {first['message']}")
    if failures or code != 0:
        details = "\n".join(f"rank {f['rank']}: {f['message']}" for f in failures)
        raise RuntimeError(f"torchrun with {processes} processes exited with code {code}\n{details}".rstrip())
    return json.loads((job_dir / METRICS_FILE).read_text())


def _rank_main(job_dir: Path) -> int:
    """One torchrun rank: run the job's unit; rank 0 into the unit's folder, others into their own."""
    from crossbfm.pipeline.executor import load_stage

    rank = int(os.environ["RANK"])
    with open(job_dir / JOB_FILE, "rb") as job:
        stage_path, context, unit, out_dir = pickle.load(job)
    if rank != 0:
        out_dir = job_dir / f"rank{rank}"
        out_dir.mkdir()
    try:
        metrics = dict(load_stage(stage_path).run_unit(context, unit, out_dir) or {})
    except Exception as exc:
        toolkit_error = isinstance(exc, CrossBFMError)
        message = str(exc) if toolkit_error else "".join(traceback.format_exception(exc)[-6:])
        report = {"rank": rank, "toolkit_error": toolkit_error, "message": message}
        (job_dir / f"error-rank{rank}.json").write_text(json.dumps(report))
        return 1
    if rank == 0:
        (job_dir / METRICS_FILE).write_text(json.dumps(metrics))
    return 0


if __name__ == "__main__":
    sys.exit(_rank_main(Path(sys.argv[1])))
