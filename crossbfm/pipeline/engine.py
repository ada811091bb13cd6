"""Planning and running the stage graph over a workspace store.

Keys. A stage's key is the sha256 of its *components*: stage name, code fingerprint (its module
and every crossbfm module it imports), canonical JSON of its parameters, the keys of its input
stages, and the versions of the libraries it declares. A unit's key covers the same stage
components (without input keys), the unit's name and fingerprint, the keys of the upstream units
it reads and the key of the stage's shared unit. So a changed parameter re-runs the stage and
everything downstream; a changed upstream clip re-runs only the units that read it; an
interrupted stage redoes only the units it had not published.

Every operation here is also a CLI command (:mod:`crossbfm.pipeline.cli`).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crossbfm.errors import ConfigError, StageFailedError, StageNotImplementedError
from crossbfm.pipeline.config import CONFIG_FILE_NAME, resolve_params, run_settings
from crossbfm.pipeline.executor import UnitTask, open_executor, stage_path
from crossbfm.pipeline.fingerprint import AstCache, code_modules, content_key, library_versions, use_file_digests
from crossbfm.pipeline.records import DamagedRecordError
from crossbfm.pipeline.registry import StageGraph, default_graph
from crossbfm.pipeline.reporting import Reporter, SilentReporter
from crossbfm.pipeline.reuse import ReuseCache, checked_out, code_fingerprint
from crossbfm.pipeline.stage import Params, StageContext, StageEntry, UnitRecord, UnitSpec
from crossbfm.pipeline.store import (
    CODE_CACHE_NAME,
    DEFAULT_WORKSPACE,
    FILE_CACHE_NAME,
    MANIFEST_NAME,
    UNIT_RECORD_NAME,
    Store,
    check_outputs,
    hash_outputs,
    host_info,
    utc_now,
    workspace_lock,
    write_json_atomic,
)


@dataclass(frozen=True)
class StageState:
    """Where one stage stands against the current configuration."""

    stage: str
    key: str
    status: str  # "fresh" | "stale" | "missing" | "corrupt" | "not implemented"
    reasons: tuple[str, ...] = ()
    components: Mapping[str, Any] = field(default_factory=dict)


@dataclass
class RunReport:
    """What a run did, per stage: "cached", "built" (with units built / reused) or "failed"."""

    workspace: Path
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)

    def metrics(self, stage: str) -> Mapping[str, Any]:
        return self.stages[stage].get("metrics", {})


class Pipeline:
    """A stage graph bound to a workspace and a resolved configuration."""

    def __init__(
        self,
        workspace: Path | str = DEFAULT_WORKSPACE,
        config_file: Path | str | None = None,
        overrides: Mapping[str, Any] | None = None,
        graph: StageGraph | None = None,
    ):
        self.workspace = Path(workspace).resolve()
        if self.workspace.exists() and not self.workspace.is_dir():
            raise ConfigError(f"workspace {self.workspace} is a file, not a folder (--workspace names a folder)")
        self.store = Store(self.workspace)
        self.graph = graph or default_graph()
        if config_file is None and (self.workspace / CONFIG_FILE_NAME).is_file():
            config_file = self.workspace / CONFIG_FILE_NAME
        self.config_file = Path(config_file) if config_file is not None else None
        self.params: dict[str, Params] = resolve_params(self.graph, self.config_file, overrides)
        self._components: dict[str, dict[str, Any]] = {}
        self._ast_cache = AstCache(self.workspace / CODE_CACHE_NAME)
        self._file_cache = ReuseCache(self.workspace / FILE_CACHE_NAME)
        self._unit_base_keys: dict[str, str] = {}

    # ---------------------------------------------------------------- keys
    def components(self, name: str) -> dict[str, Any]:
        """Everything the stage key is made of (memoised per pipeline object)."""
        if name not in self._components:
            stage_cls = self.graph[name]
            use_file_digests(self._file_cache)
            base = {
                "stage": name,
                "code": code_fingerprint(stage_cls.__module__, self._ast_cache, self._file_cache),
                "params": self.params[name].to_json(),
                "libraries": library_versions(stage_cls.libraries),
            }
            base["inputs"] = {dep: self.key(dep) for dep in self.graph[name].inputs}
            base["fingerprint"] = dict(self.graph[name]().fingerprint(self.params[name]))
            self._components[name] = base
            self._ast_cache.save()
            self._file_cache.save()
        return self._components[name]

    def key(self, name: str) -> str:
        return content_key(self.components(name))

    def _unit_base_key(self, name: str) -> str:
        """The stage components every unit key shares: no input keys, no unit-scoped parameters
        (memoised: reading library versions costs milliseconds, and a stage has hundreds of units)."""
        if name not in self._unit_base_keys:
            components = self.components(name)
            scoped = set(self.graph[name].unit_scoped_params)
            base = {k: components[k] for k in ("stage", "code", "libraries")}
            base["params"] = {k: v for k, v in components["params"].items() if k not in scoped}
            self._unit_base_keys[name] = content_key(base)
        return self._unit_base_keys[name]

    def unit_key(self, name: str, spec: UnitSpec, inputs: Mapping[str, StageEntry], shared_key: str | None) -> str:
        reads = {}
        for dep, units in sorted(spec.reads.items()):
            if dep not in inputs:
                raise ConfigError(f"stage {name!r} unit {spec.name!r} reads undeclared input {dep!r}")
            entry = inputs[dep]
            reads[dep] = entry.key if units is None else {u: entry.unit_key(u) for u in units}
        payload = {
            "base": self._unit_base_key(name),
            "unit": spec.name,
            "fingerprint": dict(spec.fingerprint),
            "reads": reads,
            "shared": shared_key,
        }
        return content_key(payload)

    # ---------------------------------------------------------------- state
    def entry(self, name: str) -> StageEntry | None:
        """The current configuration's entry of ``name``; ``None`` when absent or its manifest is damaged."""
        try:
            return self.store.read_entry(name, self.key(name))
        except DamagedRecordError:
            return None

    def unit_problems(self, stage: str, key: str, rehash: bool = False, folder: Path | None = None) -> list[str]:
        """What is wrong with a published unit (``[]`` when it is intact): a missing or damaged
        ``unit.json``, or the outputs that are missing or changed."""
        folder = self.store.unit_dir(stage, key) if folder is None else folder
        try:
            record = self.store.read_unit(stage, key, folder)
        except DamagedRecordError as exc:
            return [f"unit.json (damaged: {exc.reason})"]
        if record is None:
            return ["unit.json (unit missing)"]
        return check_outputs(folder, record["outputs"], rehash)

    def _usable_unit(self, stage: str, key: str, folder: Path) -> dict[str, Any] | None:
        """The record of the intact unit in ``folder``, else ``None``."""
        if self.unit_problems(stage, key, folder=folder):
            return None
        return self.store.read_unit(stage, key, folder)

    def damaged_outputs(self, entry: StageEntry, rehash: bool = False) -> dict[str, list[str]]:
        """``{folder label: [bad relative paths]}`` for the entry and the units it lists."""
        damaged = {}
        bad = check_outputs(entry.path, entry.manifest.get("outputs", []), rehash)
        if bad:
            damaged[f"{entry.stage}/{entry.key[:12]}"] = bad
        for unit in entry.manifest["units"]:
            if rehash:
                bad = self.unit_problems(entry.stage, unit["key"], rehash=True)
            else:
                bad = self._listed_unit_problems(entry, unit)
            if bad:
                damaged[f"{entry.stage}/units/{unit['name']}"] = bad
        self._file_cache.save()
        return damaged

    def _listed_unit_problems(self, entry: StageEntry, unit: Mapping[str, Any]) -> list[str]:
        """:meth:`unit_problems` of a unit ``entry`` lists, without reading the unit's records
        while its ``unit.json`` and the outputs the manifest lists for it are unchanged since
        they last checked out (:func:`crossbfm.pipeline.reuse.checked_out`)."""
        folder = self.store.unit_dir(entry.stage, unit["key"])
        files = [folder / UNIT_RECORD_NAME, *(folder / out["path"] for out in unit["outputs"])]
        check = functools.partial(self.unit_problems, entry.stage, unit["key"], folder=folder)
        return checked_out(self._file_cache, f"intact unit {folder}", files, check)

    def state(self, name: str) -> StageState:
        stage_cls = self.graph[name]
        components = self.components(name)
        key = self.key(name)
        if not stage_cls.implemented:
            return StageState(name, key, "not implemented", (stage_cls.description,), components)
        try:
            entry = self.store.read_entry(name, key)
        except DamagedRecordError as exc:
            reason = f"{name}/{key[:12]}: manifest.json damaged ({exc.reason})"
            return StageState(name, key, "corrupt", (reason,), components)
        if entry is not None:
            damaged = self.damaged_outputs(entry)
            if damaged:
                reasons = tuple(f"{where}: {', '.join(paths)} (changed or missing)" for where, paths in damaged.items())
                return StageState(name, key, "corrupt", reasons, components)
            return StageState(name, key, "fresh", (), components)
        try:
            latest = self.store.read_latest(name)
        except DamagedRecordError as exc:
            reasons = (f"latest.json damaged ({exc.reason}), so what changed is unknown",)
            return StageState(name, key, "stale", reasons, components)
        if latest is None:
            return StageState(name, key, "missing", ("never built in this workspace",), components)
        reasons = explain_change(latest["components"], components) + self._last_run_hint(name)
        return StageState(name, key, "stale", tuple(reasons), components)

    def last_run_params(self) -> dict[str, dict[str, Any]] | None:
        """``{stage: parameters}`` the last ``run`` in this workspace resolved, if one was recorded."""
        if not hasattr(self, "_last_run"):
            self._last_run = self.store.read_last_run()
        return self._last_run

    def _last_run_hint(self, name: str) -> list[str]:
        last = self.last_run_params()
        if last is None or name not in last or last[name] == self.params[name].to_json():
            return []
        return ["the last run used other settings (--set or --config); --last compares against those"]

    def status(self) -> list[StageState]:
        return [self.state(name) for name in self.graph.names]

    # ---------------------------------------------------------------- running
    def run(
        self,
        until: str | None = None,
        from_: str | None = None,
        only: str | None = None,
        force: tuple[str, ...] = (),
        jobs: int | None = None,
        wait: bool = False,
        reporter: Reporter | None = None,
        executor: str | None = None,
        ray_address: str | None = None,
    ) -> RunReport:
        """Bring stages up to date (see the CLI's ``run`` for the meaning of the options).
        ``executor`` / ``ray_address`` override the configuration file's (see :mod:`crossbfm.pipeline.config`)."""
        refuse_torchrun_launch()
        reporter = reporter or SilentReporter()
        selected = self._select(until, from_, only)
        for name in force:
            self.graph.index(name)
        self._refuse_unimplemented([only] if only else selected)
        if jobs is not None and jobs < 1:
            raise ConfigError(f"jobs must be >= 1, got {jobs}")
        forced = set(force)
        if from_:
            forced.update(n for n in self.graph.downstream(from_) if n in selected)
        report = RunReport(self.workspace)
        settings = run_settings(self.config_file, executor, ray_address)
        lock = workspace_lock(self.workspace, command=f"run {' '.join(selected)}", wait=wait)
        with lock, open_executor(jobs, settings) as units_executor:
            self.store.clear_tmp()
            for path in self.store.recover():
                reporter.note(
                    f"finished switching in {path.relative_to(self.workspace)} (a forced rebuild was cut off)"
                )
            self.store.write_last_run({n: p.to_json() for n, p in self.params.items()})
            for name in selected:
                if only and name != only:
                    continue
                report.stages[name] = self._run_stage(name, name in forced, units_executor, reporter, only is not None)
        return report

    def _refuse_unimplemented(self, names: list[str]) -> None:
        """Raise before any work when one of ``names`` is a stage that is not implemented yet."""
        for name in names:
            stage_cls = self.graph[name]
            if stage_cls.implemented:
                continue
            index = self.graph.index(name)
            earlier = [n for n in self.graph.names[:index] if self.graph[n].implemented]
            hint = f"; stop earlier with --until {earlier[-1]}" if earlier else ""
            raise StageNotImplementedError(
                f"stage {name!r} is not implemented yet ({stage_cls.description}){hint}; nothing was run"
            )

    def _select(self, until: str | None, from_: str | None, only: str | None) -> list[str]:
        if from_:
            self.graph.index(from_)
        if only:
            self.graph.index(only)
            return self.graph.upstream(only) + [only]
        if until is None:
            implemented = [s.name for s in self.graph.stages if s.implemented]
            until = implemented[-1] if implemented else self.graph.names[0]
        selected = self.graph.upstream(until) + [until]
        if from_ and from_ not in selected:
            raise ConfigError(f"--from {from_!r} is not upstream of --until {until!r} (stages: {', '.join(selected)})")
        return selected

    def _inputs(self, name: str, strict: bool) -> dict[str, StageEntry]:
        inputs = {}
        for dep in self.graph[name].inputs:
            entry = self.entry(dep)
            if entry is None:
                hint = "run it first (drop --only)" if strict else "it did not build"
                raise StageFailedError(f"stage {name!r} needs {dep!r}, which is not up to date; {hint}")
            inputs[dep] = entry
        return inputs

    def _run_stage(self, name: str, forced: bool, executor, reporter: Reporter, only: bool) -> dict[str, Any]:
        stage_cls = self.graph[name]
        key = self.key(name)
        state = self.state(name)
        if state.status == "not implemented":
            index = self.graph.index(name)
            hint = f"; stop earlier with --until {self.graph.names[index - 1]}" if index else ""
            raise StageNotImplementedError(f"stage {name!r} is not implemented yet ({stage_cls.description}){hint}")
        if not forced:
            for folder in self.store.staged_folders(name):  # a forced rebuild given up on
                self.store.discard(folder)
        if state.status == "fresh" and not forced:
            reporter.stage_cached(name, key)
            entry = self.entry(name)
            self._repair_latest(name, key)
            return {"status": "cached", "key": key, "metrics": entry.metrics}
        if state.status == "corrupt":
            self._drop_damaged(name)
            reporter.note(f"{name}: rebuilding damaged outputs ({'; '.join(state.reasons)})")
        start = time.perf_counter()
        stage = stage_cls()
        ctx = StageContext(params=self.params[name], inputs=self._inputs(name, only), workspace=self.workspace)
        stage.validate(ctx)
        shared_spec = stage.shared_unit(ctx)
        shared_key = None
        built, reused = [], []
        if shared_spec is not None:
            shared_key = self.unit_key(name, shared_spec, ctx.inputs, None)
            self._ensure_units(
                name, stage_cls, ctx, [(shared_spec, shared_key)], forced, executor, reporter, built, reused
            )
            ctx = dataclasses.replace(ctx, shared_dir=self._unit_home(name, shared_key, forced))
        specs = list(stage.units(ctx))
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise StageFailedError(f"stage {name!r} produced duplicate unit names")
        keyed = [(spec, self.unit_key(name, spec, ctx.inputs, shared_key)) for spec in specs]
        records = self._ensure_units(name, stage_cls, ctx, keyed, forced, executor, reporter, built, reused)
        unit_records = {r["name"]: _unit_record(r, self._unit_home(name, r["key"], forced)) for r in records}
        entry_dir = self.store.entry_dir(name, key)
        tmp_dir = self.store.new_tmp_dir(f"stage-{name}")
        finalize_start = time.perf_counter()
        metrics = dict(stage.finalize(ctx, unit_records, tmp_dir) or {})
        finalize_s = time.perf_counter() - finalize_start
        manifest = {
            "stage": name,
            "key": key,
            "params": self.params[name].to_json(),
            "inputs": self.components(name)["inputs"],
            "code": self.components(name)["code"],
            "code_modules": code_modules(stage_cls.__module__),
            "libraries": self.components(name)["libraries"],
            "shared_unit": None if shared_spec is None else {"name": shared_spec.name, "key": shared_key},
            "units": [_manifest_unit(r) for r in records],
            "outputs": hash_outputs(tmp_dir),
            "metrics": metrics,
            "run": {
                **host_info(),
                "created": utc_now(),
                "seconds": round(time.perf_counter() - start, 3),
                "finalize_seconds": round(finalize_s, 3),
                "units_built": len(built),
                "units_reused": len(reused),
                "unit_seconds": {r["name"]: r["run"]["seconds"] for r in records},
            },
        }
        if forced:
            # the old entry and its units stay valid until now; switch units first, the entry last
            staged_entry = self.store.staged_entry_dir(name, key)
            self.store.discard(staged_entry)
            self.store.publish(tmp_dir, staged_entry, MANIFEST_NAME, manifest)
            for unit_key in ([shared_key] if shared_key else []) + [r["key"] for r in records]:
                self.store.switch_in(self.store.staged_unit_dir(name, unit_key), self.store.unit_dir(name, unit_key))
            self.store.switch_in(staged_entry, entry_dir)
        else:
            if entry_dir.exists():
                self.store.discard(entry_dir)
            self.store.publish(tmp_dir, entry_dir, MANIFEST_NAME, manifest)
        write_json_atomic(self.store.latest_path(name), {"key": key, "components": self.components(name)})
        reporter.stage_built(name, key, len(built), len(reused), metrics)
        return {
            "status": "built",
            "key": key,
            "units_built": len(built),
            "units_reused": len(reused),
            "metrics": metrics,
        }

    def _unit_home(self, name: str, key: str, forced: bool) -> Path:
        """Where a unit of this run is published: its store folder, or (forced) the staging area
        the finished stage is switched in from."""
        return self.store.staged_unit_dir(name, key) if forced else self.store.unit_dir(name, key)

    def _ensure_units(self, name, stage_cls, ctx, keyed, forced, executor, reporter, built, reused) -> list[dict]:
        """Published records for ``keyed`` units, running the missing ones; in the given order.

        Forced, every unit is rebuilt into the staging area (one staged by an interrupted forced
        rebuild of the same key is kept), leaving the published unit in place meanwhile."""
        records: dict[str, dict] = {}
        todo = []
        for spec, key in keyed:
            home = self._unit_home(name, key, forced)
            record = self._usable_unit(name, key, home)
            if record is not None:
                records[key] = record
                reused.append(spec.name)
                # a crash between publishing a unit and clearing its resumable state leaves the latter
                self.store.discard(self.store.scratch_dir(name, key))
            else:
                self.store.discard(home)  # damaged, or a forced rebuild
                todo.append(UnitTask(stage_path(stage_cls), ctx, spec, key, self.workspace, home))
        failures = []
        if todo:
            reporter.stage_started(name, total=len(todo), reused=len(reused))
            try:
                for outcome in executor.run(todo):
                    if outcome.record is not None:
                        records[outcome.task.key] = outcome.record
                        built.append(outcome.task.spec.name)
                    else:
                        failures.append(f"  [{outcome.task.spec.describe()}] {outcome.error}")
                    reporter.unit_finished(name, outcome.task.spec.describe(), ok=outcome.record is not None)
            finally:  # also on Ctrl-C: the progress display is put away before the message
                reporter.stage_units_done(name)
        if failures:
            raise StageFailedError(
                f"stage {name!r}: {len(failures)} of {len(keyed)} units failed "
                f"({len(records)} finished units are kept and will not re-run):\n" + "\n".join(failures)
            )
        return [records[key] for _, key in keyed]

    def _drop_damaged(self, name: str) -> None:
        entry_dir = self.store.entry_dir(name, self.key(name))
        entry = self.entry(name)
        if entry is not None:
            for unit in entry.manifest["units"]:
                if self.unit_problems(name, unit["key"]):
                    self.store.discard(self.store.unit_dir(name, unit["key"]))
        self.store.discard(entry_dir)  # a damaged manifest's units are checked one by one as they are needed

    def _repair_latest(self, name: str, key: str) -> None:
        try:
            if self.store.read_latest(name) is not None:
                return
        except DamagedRecordError:
            pass
        write_json_atomic(self.store.latest_path(name), {"key": key, "components": self.components(name)})

    # ---------------------------------------------------------------- inspection
    def show(self, name: str) -> dict[str, Any]:
        """The current entry's manifest (or, if not built or damaged, the state and its reasons)."""
        self.graph.index(name)
        entry = self.entry(name)
        if entry is None:
            state = self.state(name)
            return {"stage": name, "key": state.key, "status": state.status, "reasons": list(state.reasons)}
        lineage = {dep: {"key": k, "lineage": self.show_lineage(dep)} for dep, k in entry.manifest["inputs"].items()}
        return {**entry.manifest, "status": "fresh", "lineage": lineage}

    def show_lineage(self, name: str) -> dict[str, str]:
        return {dep: self.key(dep) for dep in self.graph.upstream(name)}

    def verify(self) -> dict[str, dict[str, list[str]]]:
        """Re-hash every output and check every record in the store: ``{entry: {folder: [bad paths]}}``
        (:func:`crossbfm.pipeline.upkeep.verify_store`)."""
        from crossbfm.pipeline.upkeep import verify_store

        return verify_store(self)

    def gc(self, dry_run: bool = False, wait: bool = False) -> list[Path]:
        """Drop what the current configuration does not reference (:func:`crossbfm.pipeline.upkeep.collect_garbage`)."""
        from crossbfm.pipeline.upkeep import collect_garbage

        return collect_garbage(self, dry_run=dry_run, wait=wait)


def refuse_torchrun_launch() -> None:
    """A run is planned and published by one driver: started by ``torchrun``, every rank would run
    the whole pipeline. Data-parallel stages launch torchrun per unit themselves."""
    world_size = os.environ.get("WORLD_SIZE", "1")
    if world_size != "1":
        raise ConfigError(
            f"pipeline run was started by torchrun (WORLD_SIZE={world_size}); start it once and give the "
            "training stages their processes instead (run --nproc N, or --set encoder.processes=N): "
            "each training unit then launches its own torchrun group"
        )


def explain_change(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """Human-readable reasons why ``new`` components differ from the last built ``old`` ones."""
    reasons = []
    for param in sorted(set(old.get("params", {})) | set(new.get("params", {}))):
        before, after = old.get("params", {}).get(param), new.get("params", {}).get(param)
        if before != after:
            reasons.append(f"parameter {param}: {before!r} -> {after!r}")
    if old.get("code") != new.get("code"):
        reasons.append("code changed")
    for lib in sorted(set(old.get("libraries", {})) | set(new.get("libraries", {}))):
        before, after = old.get("libraries", {}).get(lib), new.get("libraries", {}).get(lib)
        if before != after:
            reasons.append(f"library {lib}: {before} -> {after}")
    for part in sorted(set(old.get("fingerprint", {})) | set(new.get("fingerprint", {}))):
        if old.get("fingerprint", {}).get(part) != new.get("fingerprint", {}).get(part):
            reasons.append(f"{part} changed")
    for dep in sorted(set(old.get("inputs", {})) | set(new.get("inputs", {}))):
        if old.get("inputs", {}).get(dep) != new.get("inputs", {}).get(dep):
            reasons.append(f"input {dep} changed")
    return reasons or ["built with different components"]


def _unit_record(record: Mapping[str, Any], folder: Path) -> UnitRecord:
    return UnitRecord(
        name=record["name"],
        key=record["key"],
        metrics=record["metrics"],
        outputs=tuple(record["outputs"]),
        seconds=record["run"]["seconds"],
        folder=folder,
    )


def _manifest_unit(record: Mapping[str, Any]) -> dict[str, Any]:
    return {k: record[k] for k in ("name", "key", "metrics", "outputs")}
