"""The stage interface: what every pipeline stage implements.

A stage is a class with frozen-dataclass parameters, the names of the upstream stages it reads,
and a split of its work into *units* (one per clip, or per clip x robot). The engine computes a
content key per stage and per unit, skips what is already in the store, runs the missing units
(possibly in other processes), publishes each unit atomically and writes the stage manifest last.

Stages never touch the store layout themselves: a unit writes plain files into the folder it is
given, and reads its inputs through :class:`StageEntry`. Heavy libraries (torch, mujoco, ...)
are imported inside methods so that planning a cached run stays fast.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from crossbfm.errors import StageNotImplementedError

JSONValue = Any  # str | int | float | bool | None | list | dict of those


@dataclass(frozen=True, kw_only=True)
class Params:
    """Base of every stage's parameters. Subclasses are ``@dataclass(frozen=True, kw_only=True)``.

    Field types are limited to what canonical JSON can express: ``bool``, ``int``, ``float``,
    ``str``, ``Literal[...]``, ``tuple[...]`` of those, and ``X | None``. The engine validates
    values from TOML and ``--set`` against the annotations.
    """

    def to_json(self) -> dict[str, JSONValue]:
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}


def _jsonable(value: Any) -> JSONValue:
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    return value


@dataclass(frozen=True)
class UnitSpec:
    """One independently cached piece of a stage's work.

    Attributes:
        name: Unique within the stage; also the unit's folder name (``clip`` or ``clip/robot``
            become ``clip`` and ``clip__robot``; use :func:`unit_name`).
        reads: For each upstream stage, the names of its units this unit reads. Their keys
            go into this unit's key, so a change in one upstream clip re-runs only the units
            that read it. An upstream stage listed with ``None`` means "the whole entry".
        fingerprint: Extra content that determines the result (a robot config's hash, a model
            file's hash). Must be canonical JSON.
        labels: Context for messages: ``{"clip": ..., "robot": ...}``.
    """

    name: str
    reads: Mapping[str, tuple[str, ...] | None] = field(default_factory=dict)
    fingerprint: Mapping[str, JSONValue] = field(default_factory=dict)
    labels: Mapping[str, str] = field(default_factory=dict)

    def describe(self) -> str:
        if not self.labels:
            return self.name
        return " ".join(f"{k}={v}" for k, v in self.labels.items())


def unit_name(*parts: str) -> str:
    """Join parts (clip, robot, ...) into a unit name that is also a safe folder name."""
    for part in parts:
        if not part or "/" in part or "__" in part or part.startswith("."):
            raise ValueError(f"unit name part {part!r} must be non-empty, without '/', '__' or a leading '.'")
    return "__".join(parts)


@dataclass(frozen=True)
class UnitResources:
    """What one unit of a stage occupies while it runs, for executors that schedule by resources (Ray).

    Attributes:
        cpus: Cores the unit's work uses (its math libraries get as many threads).
        gpus: GPUs the unit uses when the cluster has them (0: never); a cluster without GPUs
            runs it on CPUs, as the stage's ``device = "auto"`` does on one machine.
    """

    cpus: float = 1.0
    gpus: float = 0.0

    @classmethod
    def training(cls, threads: int, processes: int, device: str) -> UnitResources:
        """A training unit's: ``processes`` data-parallel processes of ``threads`` CPU threads
        each and, unless ``device`` is ``"cpu"``, one GPU each."""
        return cls(cpus=threads * processes, gpus=0 if device == "cpu" else processes)

    def __post_init__(self) -> None:
        if self.cpus <= 0 or self.gpus < 0:
            raise ValueError(f"unit resources need cpus > 0 and gpus >= 0, got {self}")


@dataclass(frozen=True)
class UnitRecord:
    """A published unit as recorded in a stage manifest."""

    name: str
    key: str
    metrics: Mapping[str, JSONValue]
    outputs: tuple[Mapping[str, JSONValue], ...]  # {"path", "sha256", "bytes"}
    seconds: float
    folder: Path | None = None
    """The unit's published files (set by the engine for :meth:`Stage.finalize`)."""


@dataclass(frozen=True)
class StageEntry:
    """Read-only view of a published stage entry in the store."""

    stage: str
    key: str
    path: Path  # store/<stage>/<key>
    store_root: Path  # store/
    manifest: Mapping[str, JSONValue]

    @property
    def params(self) -> Mapping[str, JSONValue]:
        return self.manifest["params"]

    @property
    def metrics(self) -> Mapping[str, JSONValue]:
        return self.manifest.get("metrics", {})

    @property
    def unit_names(self) -> list[str]:
        return [u["name"] for u in self.manifest["units"]]

    def unit(self, name: str) -> Mapping[str, JSONValue]:
        for record in self.manifest["units"]:
            if record["name"] == name:
                return record
        raise KeyError(f"stage {self.stage!r} has no unit {name!r}; units: {self.unit_names}")

    def unit_key(self, name: str) -> str:
        return self.unit(name)["key"]

    def unit_dir(self, name: str) -> Path:
        """Folder holding the files that unit ``name`` wrote."""
        return self.store_root / self.stage / "units" / self.unit_key(name)

    def file(self, relpath: str) -> Path:
        """A stage-level output written by :meth:`Stage.finalize`."""
        return self.path / relpath


@dataclass(frozen=True)
class StageContext:
    """What a stage sees while it plans and runs."""

    params: Params
    inputs: Mapping[str, StageEntry]
    workspace: Path
    shared_dir: Path | None = None
    """Folder of the stage's shared unit (see :meth:`Stage.shared_unit`) once it is built."""
    scratch_dir: Path | None = None
    """While a unit runs: a folder (not yet created) named by the unit's key that survives an
    interrupted attempt and is deleted once the unit is published. Long units keep resumable
    checkpoints there; a changed key (parameters, code, inputs) never resumes a stale one."""

    def input(self, stage: str) -> StageEntry:
        try:
            return self.inputs[stage]
        except KeyError:
            raise KeyError(f"stage input {stage!r} not declared; declared: {sorted(self.inputs)}") from None


class Stage:
    """Base class of pipeline stages. Subclasses set the class attributes and override methods.

    Class attributes:
        name: Registry name (``ingest``, ``retarget``, ...).
        Params: The frozen parameter dataclass.
        inputs: Upstream stage names whose entries this stage reads.
        libraries: Distributions whose versions change results; they enter the content key.
        implemented: ``False`` registers a planned stage that refuses to run.
        description: One line for ``pipeline stages``.
        unit_scoped_params: Parameters that only choose which units exist or reach units
            through their :attr:`UnitSpec.fingerprint` (a clip filter, the robot list). They stay
            in the stage key but are left out of unit keys, so adding a robot runs only that
            robot's units.
        unit_resources: What each unit occupies (:meth:`resources` may refine it per parameters).
    """

    name: ClassVar[str]
    Params: ClassVar[type[Params]] = Params
    inputs: ClassVar[tuple[str, ...]] = ()
    libraries: ClassVar[tuple[str, ...]] = ("numpy",)
    implemented: ClassVar[bool] = True
    description: ClassVar[str] = ""
    unit_scoped_params: ClassVar[tuple[str, ...]] = ()
    unit_resources: ClassVar[UnitResources] = UnitResources()

    def resources(self, params: Params) -> UnitResources:
        """What each unit occupies under ``params`` (default :attr:`unit_resources`)."""
        return self.unit_resources

    def processes(self, params: Params) -> int:
        """Data-parallel processes each unit trains with (default 1: the unit runs in one process).
        ``N > 1`` runs :meth:`run_unit` in each of ``N`` torchrun processes, which must train
        through :mod:`crossbfm.distributed`; rank 0's folder is published
        (:mod:`crossbfm.pipeline.torchrun`). ``N`` changes the result, so it must be a parameter."""
        return 1

    def validate(self, ctx: StageContext) -> None:
        """Check everything that can be checked before work starts (raise ``CrossBFMError``)."""

    def fingerprint(self, params: Params) -> Mapping[str, JSONValue]:
        """Content outside parameters and code that decides results (robot configs, model files,
        which robots resolve); it enters the stage key. Computed without upstream entries, on every
        plan, so keep it cheap. Per-unit parts belong in :attr:`UnitSpec.fingerprint` too."""
        return {}

    def shared_unit(self, ctx: StageContext) -> UnitSpec | None:
        """Optional unit built before all others (a trained model, a normaliser...).

        It runs through :meth:`run_unit` like any unit; its key enters every other unit's key and
        its folder is ``ctx.shared_dir`` while the other units run and in :meth:`finalize`.
        """
        return None

    def units(self, ctx: StageContext) -> Sequence[UnitSpec]:
        """Split the work. Default: one unit reading every upstream entry whole."""
        return [UnitSpec("all", reads={name: None for name in self.inputs})]

    def run_unit(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping[str, JSONValue]:
        """Do one unit's work, writing files under ``out_dir``; return its metrics (JSON)."""
        raise StageNotImplementedError(
            f"stage {self.name!r} is registered but not implemented yet; "
            f"run with --until set to an earlier stage"
        )

    def finalize(
        self, ctx: StageContext, units: Mapping[str, UnitRecord], out_dir: Path
    ) -> Mapping[str, JSONValue]:
        """Combine finished units: write stage-level files under ``out_dir``, return metrics."""
        return {}


class PlannedStage(Stage):
    """A stage that is part of the graph but not built yet: it refuses to run, never fakes."""

    implemented = False

    def units(self, ctx: StageContext) -> Sequence[UnitSpec]:
        raise StageNotImplementedError(
            f"stage {self.name!r} is not implemented yet (planned: {self.description}); "
            f"use --until with an earlier stage"
        )


def canonical_json(value: JSONValue) -> bytes:
    """Canonical JSON bytes: sorted keys, no whitespace, finite floats only."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
