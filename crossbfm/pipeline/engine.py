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
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crossbfm.errors import ConfigError, StageFailedError, StageNotImplementedError
from crossbfm.pipeline.config import CONFIG_FILE_NAME, resolve_params
from crossbfm.pipeline.executor import UnitTask, make_executor, stage_path
from crossbfm.pipeline.fingerprint import code_fingerprint, code_modules, content_key, library_versions
from crossbfm.pipeline.registry import StageGraph, default_graph
from crossbfm.pipeline.reporting import Reporter, SilentReporter
from crossbfm.pipeline.stage import Params, StageContext, StageEntry, UnitRecord, UnitSpec
from crossbfm.pipeline.store import (
    DEFAULT_WORKSPACE,
    MANIFEST_NAME,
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
        self.store = Store(self.workspace)
        self.graph = graph or default_graph()
        if config_file is None and (self.workspace / CONFIG_FILE_NAME).is_file():
            config_file = self.workspace / CONFIG_FILE_NAME
        self.config_file = Path(config_file) if config_file is not None else None
        self.params: dict[str, Params] = resolve_params(self.graph, self.config_file, overrides)
        self._components: dict[str, dict[str, Any]] = {}
        self._unit_base_keys: dict[str, str] = {}

    # ---------------------------------------------------------------- keys
    def components(self, name: str) -> dict[str, Any]:
        """Everything the stage key is made of (memoised per pipeline object)."""
        if name not in self._components:
            stage_cls = self.graph[name]
            base = {
                "stage": name,
                "code": code_fingerprint(stage_cls.__module__),
                "params": self.params[name].to_json(),
                "libraries": library_versions(stage_cls.libraries),
            }
            base["inputs"] = {dep: self.key(dep) for dep in self.graph[name].inputs}
            base["fingerprint"] = dict(self.graph[name]().fingerprint(self.params[name]))
            self._components[name] = base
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
        return self.store.read_entry(name, self.key(name))

    def damaged_outputs(self, entry: StageEntry, rehash: bool = False) -> dict[str, list[str]]:
        """``{folder label: [bad relative paths]}`` for the entry and the units it lists."""
        damaged = {}
        bad = check_outputs(entry.path, entry.manifest.get("outputs", []), rehash)
        if bad:
            damaged[f"{entry.stage}/{entry.key[:12]}"] = bad
        for unit in entry.manifest["units"]:
            folder = self.store.unit_dir(entry.stage, unit["key"])
            record = self.store.read_unit(entry.stage, unit["key"])
            if record is None:
                damaged[f"{entry.stage}/units/{unit['name']}"] = ["unit.json (unit missing)"]
                continue
            bad = check_outputs(folder, record["outputs"], rehash)
            if bad:
                damaged[f"{entry.stage}/units/{unit['name']}"] = bad
        return damaged

    def state(self, name: str) -> StageState:
        stage_cls = self.graph[name]
        components = self.components(name)
        key = self.key(name)
        if not stage_cls.implemented:
            return StageState(name, key, "not implemented", (stage_cls.description,), components)
        entry = self.store.read_entry(name, key)
        if entry is not None:
            damaged = self.damaged_outputs(entry)
            if damaged:
                reasons = tuple(f"{where}: {', '.join(paths)} changed on disk" for where, paths in damaged.items())
                return StageState(name, key, "corrupt", reasons, components)
            return StageState(name, key, "fresh", (), components)
        latest = self.store.read_latest(name)
        if latest is None:
            return StageState(name, key, "missing", ("never built in this workspace",), components)
        return StageState(name, key, "stale", tuple(explain_change(latest["components"], components)), components)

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
    ) -> RunReport:
        """Bring stages up to date (see the CLI's ``run`` for the meaning of the options)."""
        reporter = reporter or SilentReporter()
        selected = self._select(until, from_, only)
        forced = set(force)
        for name in force:
            self.graph.index(name)
        if from_:
            forced.update(n for n in self.graph.downstream(from_) if n in selected)
        report = RunReport(self.workspace)
        executor = make_executor(jobs)
        with workspace_lock(self.workspace, command=f"run {' '.join(selected)}", wait=wait):
            self.store.clear_tmp()
            for name in selected:
                if only and name != only:
                    continue
                report.stages[name] = self._run_stage(name, name in forced, executor, reporter, only is not None)
        return report

    def _select(self, until: str | None, from_: str | None, only: str | None) -> list[str]:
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
        if state.status == "fresh" and not forced:
            reporter.stage_cached(name, key)
            entry = self.entry(name)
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
            record = self._ensure_units(name, stage_cls, ctx, [(shared_spec, shared_key)], forced, executor, reporter, built, reused)[0]
            ctx = dataclasses.replace(ctx, shared_dir=self.store.unit_dir(name, record["key"]))
        specs = list(stage.units(ctx))
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise StageFailedError(f"stage {name!r} produced duplicate unit names")
        keyed = [(spec, self.unit_key(name, spec, ctx.inputs, shared_key)) for spec in specs]
        records = self._ensure_units(name, stage_cls, ctx, keyed, forced, executor, reporter, built, reused)
        unit_records = {r["name"]: _unit_record(r) for r in records}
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
        if entry_dir.exists():
            self.store.discard(entry_dir)
        self.store.publish(tmp_dir, entry_dir, MANIFEST_NAME, manifest)
        write_json_atomic(self.store.latest_path(name), {"key": key, "components": self.components(name)})
        reporter.stage_built(name, key, len(built), len(reused), metrics)
        return {"status": "built", "key": key, "units_built": len(built), "units_reused": len(reused), "metrics": metrics}

    def _ensure_units(self, name, stage_cls, ctx, keyed, forced, executor, reporter, built, reused) -> list[dict]:
        """Published records for ``keyed`` units, running the missing ones; in the given order."""
        records: dict[str, dict] = {}
        todo = []
        for spec, key in keyed:
            record = None if forced else self.store.read_unit(name, key)
            if record is not None and not check_outputs(self.store.unit_dir(name, key), record["outputs"]):
                records[key] = record
                reused.append(spec.name)
                # a crash between publishing a unit and clearing its resumable state leaves the latter
                self.store.discard(self.store.scratch_dir(name, key))
            else:
                if record is not None or forced:
                    self.store.discard(self.store.unit_dir(name, key))
                todo.append(UnitTask(stage_path(stage_cls), ctx, spec, key, self.workspace))
        failures = []
        if todo:
            reporter.stage_started(name, total=len(todo), reused=len(reused))
            for outcome in executor.run(todo):
                if outcome.record is not None:
                    records[outcome.task.key] = outcome.record
                    built.append(outcome.task.spec.name)
                else:
                    failures.append(f"  [{outcome.task.spec.describe()}] {outcome.error}")
                reporter.unit_finished(name, outcome.task.spec.describe(), ok=outcome.record is not None)
            reporter.stage_units_done(name)
        if failures:
            raise StageFailedError(
                f"stage {name!r}: {len(failures)} of {len(keyed)} units failed "
                f"({len(records)} finished units are kept and will not re-run):\n" + "\n".join(failures)
            )
        return [records[key] for _, key in keyed]

    def _drop_damaged(self, name: str) -> None:
        entry = self.entry(name)
        if entry is None:
            return
        for unit in entry.manifest["units"]:
            folder = self.store.unit_dir(name, unit["key"])
            record = self.store.read_unit(name, unit["key"])
            if record is None or check_outputs(folder, record["outputs"]):
                self.store.discard(folder)
        self.store.discard(entry.path)

    # ---------------------------------------------------------------- inspection
    def show(self, name: str) -> dict[str, Any]:
        """The current entry's manifest (or, if not built, the state and the components)."""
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
        """Re-hash every output of every stage entry in the store: ``{entry: {folder: [bad paths]}}``."""
        problems: dict[str, dict[str, list[str]]] = {}
        for stage in self.store.stages_on_disk():
            for key in self.store.entry_keys(stage):
                entry = self.store.read_entry(stage, key)
                if entry is None:
                    continue
                damaged = self.damaged_outputs(entry, rehash=True)
                if damaged:
                    problems[f"{stage}/{key}"] = damaged
        return problems

    def gc(self, dry_run: bool = False, wait: bool = False) -> list[Path]:
        """Drop store entries and units the current configuration does not reference, and the
        resumable state of interrupted units."""
        keep_entries = {(n, self.key(n)) for n in self.graph.names}
        keep_units: set[tuple[str, str]] = set()
        for stage, key in keep_entries:
            entry = self.store.read_entry(stage, key)
            if entry is None:
                continue
            keep_units.update((stage, u["key"]) for u in entry.manifest["units"])
            if entry.manifest.get("shared_unit"):
                keep_units.add((stage, entry.manifest["shared_unit"]["key"]))
        removed = []
        with workspace_lock(self.workspace, command="gc", wait=wait):
            for stage in self.store.stages_on_disk():
                for key in self.store.entry_keys(stage):
                    if (stage, key) not in keep_entries:
                        removed.append(self.store.entry_dir(stage, key))
                for key in self.store.unit_keys(stage):
                    if (stage, key) not in keep_units:
                        removed.append(self.store.unit_dir(stage, key))
                # resumable state of interrupted units whose key the configuration no longer has
                removed.extend(self.store.scratch_dir(stage, key) for key in self.store.scratch_keys(stage))
            if not dry_run:
                for path in removed:
                    self.store.discard(path)
                self.store.clear_tmp()
        return removed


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


def _unit_record(record: Mapping[str, Any]) -> UnitRecord:
    return UnitRecord(
        name=record["name"],
        key=record["key"],
        metrics=record["metrics"],
        outputs=tuple(record["outputs"]),
        seconds=record["run"]["seconds"],
    )


def _manifest_unit(record: Mapping[str, Any]) -> dict[str, Any]:
    return {k: record[k] for k in ("name", "key", "metrics", "outputs")}
