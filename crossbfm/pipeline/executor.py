"""Where units run. One small interface, so a distributed engine (Ray) plugs in without touching stages.

An executor receives picklable :class:`UnitTask` objects and yields :class:`UnitOutcome` as units
finish, in any order. The work itself is :func:`execute_unit`, which runs the stage's
``run_unit`` into a temp folder, hashes every file, and publishes the unit atomically; an executor
only decides where that function runs: :mod:`crossbfm.pipeline.ray_executor` submits it as a Ray
task over a workspace on a shared file system. A unit of a data-parallel stage
(:meth:`~crossbfm.pipeline.stage.Stage.processes` > 1) runs as a torchrun group wherever its
``execute_unit`` runs (:mod:`crossbfm.pipeline.torchrun`). :func:`open_executor` picks one from the run settings.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import shutil
import signal
import time
import traceback
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from crossbfm.errors import CrossBFMError
from crossbfm.pipeline.config import RunSettings
from crossbfm.pipeline.stage import Stage, StageContext, UnitSpec, canonical_json
from crossbfm.pipeline.store import UNIT_RECORD_NAME, Store, hash_outputs, host_info, utc_now

if TYPE_CHECKING:
    from concurrent.futures import ProcessPoolExecutor


@dataclass(frozen=True)
class UnitTask:
    stage_path: str  # "module:Class", importable in any worker
    context: StageContext
    spec: UnitSpec
    key: str
    workspace: Path
    publish_dir: Path | None = None  # where the unit is published (default: its folder in the store)


@dataclass(frozen=True)
class UnitOutcome:
    task: UnitTask
    record: dict[str, Any] | None  # the published unit.json on success
    error: str | None = None
    unexpected: bool = False  # an exception outside the project's error tree (a bug)


def stage_path(stage_cls: type[Stage]) -> str:
    return f"{stage_cls.__module__}:{stage_cls.__qualname__}"


def load_stage(path: str) -> Stage:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)()


def execute_unit(task: UnitTask) -> UnitOutcome:
    """Run one unit and publish it; never raises (failures come back as outcomes)."""
    store = Store(task.workspace)
    tmp_dir = store.new_tmp_dir(f"unit-{task.key[:16]}")
    start = time.perf_counter()
    try:
        stage = load_stage(task.stage_path)
        scratch_dir = store.scratch_dir(stage.name, task.key)
        context = dataclasses.replace(task.context, scratch_dir=scratch_dir)
        metrics = _run_unit(stage, task, context, store, tmp_dir)
        try:
            canonical_json(metrics)
        except (TypeError, ValueError) as exc:
            raise CrossBFMError(f"unit metrics must be finite JSON values ({exc}): {metrics!r:.300}") from None
        seconds = time.perf_counter() - start
        record = {
            "stage": stage.name,
            "name": task.spec.name,
            "key": task.key,
            "metrics": metrics,
            "outputs": hash_outputs(tmp_dir),
            "run": {**host_info(), "seconds": round(seconds, 3), "finished": utc_now()},
        }
        final_dir = task.publish_dir or store.unit_dir(stage.name, task.key)
        store.publish(tmp_dir, final_dir, UNIT_RECORD_NAME, record)
        shutil.rmtree(scratch_dir, ignore_errors=True)
        return UnitOutcome(task, store.read_unit(stage.name, task.key, final_dir))
    except CrossBFMError as exc:
        store.discard(tmp_dir)
        return UnitOutcome(task, None, f"{type(exc).__name__}: {exc}")
    except Exception as exc:  # a bug: report it with its traceback, keep the other units going
        store.discard(tmp_dir)
        detail = "".join(traceback.format_exception(exc)[-6:])
        return UnitOutcome(task, None, f"{type(exc).__name__}: {exc}\n{detail}", unexpected=True)


def _run_unit(stage: Stage, task: UnitTask, context: StageContext, store: Store, out_dir: Path) -> dict[str, Any]:
    """The unit's metrics, its files written to ``out_dir``: here, or in a torchrun group of the
    stage's data-parallel processes (:mod:`crossbfm.pipeline.torchrun`)."""
    processes = stage.processes(context.params)
    if processes <= 1:
        return dict(stage.run_unit(context, task.spec, out_dir) or {})
    from crossbfm.pipeline.torchrun import run_unit_data_parallel

    job_dir = store.new_tmp_dir(f"torchrun-{task.key[:16]}")
    try:
        return run_unit_data_parallel(task.stage_path, context, task.spec, out_dir, job_dir, processes)
    finally:
        store.discard(job_dir)


class Executor(Protocol):
    """Runs unit tasks somewhere and yields their outcomes as they finish."""

    jobs: int

    def run(self, tasks: Sequence[UnitTask]) -> Iterator[UnitOutcome]: ...

    def close(self) -> None:
        """Release what the runs held (a cluster connection); called once, after the last run."""


class InlineExecutor:
    """Runs units one after another in this process (``--jobs 1``; easiest to debug)."""

    jobs = 1

    def run(self, tasks: Sequence[UnitTask]) -> Iterator[UnitOutcome]:
        for task in tasks:
            yield execute_unit(task)

    def close(self) -> None:
        pass


def _init_worker() -> None:
    # One worker per core: math libraries imported later in the worker use one thread each.
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[name] = "1"
    # Ctrl-C reaches the whole process group: the main process handles it and stops the workers
    # (a worker interrupted on its own would print a traceback and break the pool).
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and terminate the workers now (their units are not published;
    their temp folders are cleared by the next run, their resumable state is kept)."""
    # shutdown() forgets both the processes and the thread that manages them
    processes = list((getattr(pool, "_processes", None) or {}).values())
    manager = getattr(pool, "_executor_manager_thread", None)
    terminate = getattr(pool, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:
        terminate()
    else:
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()
    for process in processes:
        process.join(timeout=5)
    if manager is not None:
        # Before Python 3.12 the interpreter's exit hook wakes the manager thread without a lock
        # while that thread may be closing its wake-up pipe ("OSError: Bad file descriptor" on
        # exit); once the thread has finished, the pipe is closed and the hook does nothing.
        manager.join(timeout=5)


class LocalProcessExecutor:
    """A pool of ``jobs`` worker processes on this machine (spawned, so no inherited state)."""

    def __init__(self, jobs: int):
        self.jobs = max(1, jobs)

    def run(self, tasks: Sequence[UnitTask]) -> Iterator[UnitOutcome]:
        if len(tasks) <= 1:
            # A single unit (a training run) gets this process and all its threads.
            yield from InlineExecutor().run(tasks)
            return
        # imported here: a run with every stage cached starts no pool and skips importing multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        from multiprocessing import get_context

        context = get_context("spawn")
        pool = ProcessPoolExecutor(self.jobs, mp_context=context, initializer=_init_worker)
        try:
            submitted = {pool.submit(execute_unit, task): task for task in tasks}
            pending = set(submitted)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    try:
                        outcome = future.result()
                    except Exception as exc:  # the worker process died (killed, out of memory)
                        outcome = UnitOutcome(submitted[future], None, f"worker died: {exc!r}", unexpected=True)
                    yield outcome
        except BaseException:  # Ctrl-C, or the caller stopped early: do not wait for running units
            _stop_workers(pool)
            raise
        pool.shutdown(wait=True)

    def close(self) -> None:
        pass  # each run's pool is gone when the run is


@contextmanager
def open_executor(jobs: int | None, settings: RunSettings | None = None) -> Iterator[Executor]:
    """The executor the settings name (``jobs``: local workers, or the CPUs of a local Ray cluster),
    closed on the way out (``None``: the local pool)."""
    if settings is not None and settings.executor == "ray":
        from crossbfm.pipeline.ray_executor import RayExecutor

        executor: Executor = RayExecutor(settings.ray_address, jobs)
    else:
        count = jobs if jobs is not None else (os.cpu_count() or 1)
        executor = InlineExecutor() if count <= 1 else LocalProcessExecutor(count)
    try:
        yield executor
    finally:
        executor.close()
