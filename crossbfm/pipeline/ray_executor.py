"""Units as Ray tasks: the same :func:`~crossbfm.pipeline.executor.execute_unit`, on a Ray cluster.

Each unit is one task running ``execute_unit`` with the resources its stage declares
(:meth:`~crossbfm.pipeline.stage.Stage.resources`; GPUs only where the cluster has them). Tasks
read and publish through the workspace path the driver gives them, so the workspace must be a
folder every node mounts at the same path (NFS, a cluster file system). Publishing is a rename:
when two attempts of a unit finish (a retry racing a slow node), the first rename wins and the
other's folder is dropped; both return the winner's record.

A worker process lost mid-unit (killed, out of memory, its node gone) is a system failure that
Ray retries (``retries`` times) with a fresh temp folder; the unit's resumable scratch state is
kept. A unit's own error is not retried: it comes back as a failed outcome, as with the local pool.
Ctrl-C (or a caller that stops early) cancels every task not finished yet.

The executor joins the cluster when it gets its first tasks (a fully cached run never starts
Ray) and leaves it on :meth:`RayExecutor.close`; without an address the cluster is a local one of
``jobs`` CPUs started for the run and stopped with it.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import Any

from crossbfm.errors import ConfigError
from crossbfm.pipeline.executor import UnitOutcome, UnitTask, execute_unit, load_stage
from crossbfm.pipeline.stage import UnitResources

WAIT_POLL_S = 0.5  # ray.wait returns at least this often, so Ctrl-C is handled promptly


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "executor 'ray' needs the ray package: pip install 'crossbfm[ray]' -c scripts/constraints.txt"
        ) from None
    return ray


class RayExecutor:
    """Runs unit tasks on a Ray cluster (``address``) or on a local one started for the run."""

    def __init__(self, address: str | None = None, jobs: int | None = None, retries: int = 3):
        self.address = address
        self.retries = retries
        self._local_cpus = jobs if jobs is not None else (os.cpu_count() or 1)
        self.jobs = self._local_cpus
        self._joined = False

    def _connect(self, ray: Any) -> None:
        """Join the cluster (or start a local one) unless this process already has."""
        if ray.is_initialized():
            return
        options: dict[str, Any] = {"include_dashboard": False, "logging_level": "WARNING", "configure_logging": True}
        try:
            if self.address is None:
                ray.init(num_cpus=self._local_cpus, **options)
            else:
                ray.init(address=self.address, **options)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = "a local Ray cluster" if self.address is None else f"the Ray cluster at {self.address}"
            raise ConfigError(f"cannot start or reach {where}: {exc} (check ray_address / --ray-address)") from None
        self.jobs = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._joined = True

    def close(self) -> None:
        """Leave the cluster this executor joined (a local one stops)."""
        if self._joined:
            _import_ray().shutdown()
            self._joined = False

    def _options(self, task: UnitTask, node_cpus: float, has_gpus: bool) -> dict[str, Any]:
        stage = load_stage(task.stage_path)
        wanted: UnitResources = stage.resources(task.context.params)
        return {
            "num_cpus": min(wanted.cpus, node_cpus),  # more than the largest node has would never be scheduled
            "num_gpus": wanted.gpus if has_gpus else 0,
            "max_retries": self.retries,
            "retry_exceptions": False,  # execute_unit never raises; an exception is a lost worker
            "name": f"{stage.name}:{task.spec.name}",
        }

    def run(self, tasks: Sequence[UnitTask]) -> Iterator[UnitOutcome]:
        if not tasks:
            return
        ray = _import_ray()
        self._connect(ray)
        remote = ray.remote(execute_unit)
        nodes = [node["Resources"] for node in ray.nodes() if node["Alive"]]
        node_cpus = max(node.get("CPU", 0.0) for node in nodes)
        has_gpus = any(node.get("GPU", 0.0) > 0 for node in nodes)
        options = [self._options(task, node_cpus, has_gpus) for task in tasks]
        submitted = {remote.options(**opts).remote(task): task for task, opts in zip(tasks, options, strict=True)}
        pending = list(submitted)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1, timeout=WAIT_POLL_S)
                for ref in done:
                    try:
                        outcome = ray.get(ref)
                    except Exception as exc:  # the retries were used up (workers kept dying) or the task was cancelled
                        outcome = UnitOutcome(submitted[ref], None, f"worker died: {exc!r:.500}", unexpected=True)
                    yield outcome
        except BaseException:  # Ctrl-C, or the caller stopped early: cancel what is outstanding
            # not force=True: killing workers while their replies are in flight trips a check in
            # Ray 2.60's task manager that aborts the driver ("Tried to complete task that was not
            # pending"); an interrupted unit publishes nothing (atomic publish), so a
            # KeyboardInterrupt in the task is enough
            for ref in pending:
                ray.cancel(ref, force=False)
            raise
