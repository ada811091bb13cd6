"""Configuration: stage parameter defaults, a TOML file, and ``--set stage.param=value`` overrides.

Precedence, lowest first: the dataclass defaults shipped with each stage, the TOML file
(``pipeline.toml`` in the workspace, or ``--config FILE``), then ``--set`` overrides. Tables are
stage names, keys are parameter names::

    [ingest]
    source = "lafan"
    lafan_dir = "/data/lafan1"

    [retarget]
    robots = ["g1", "t1"]

Where units run is set by top-level keys before the tables (``--executor`` / ``--ray-address``
override them); it never enters a key, so switching executors reuses everything built::

    executor = "ray"                 # "local" (default): a process pool on this machine
    ray_address = "10.0.0.1:6379"    # a running Ray cluster; unset: start one on this machine

Unknown stages or parameters and values of the wrong type are :class:`ConfigError` with a
did-you-mean suggestion. Resolving never mutates anything: it returns new frozen objects.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from crossbfm.errors import ConfigError
from crossbfm.pipeline.registry import StageGraph
from crossbfm.pipeline.stage import Params

CONFIG_FILE_NAME = "pipeline.toml"


@dataclass(frozen=True, kw_only=True)
class RunSettings:
    """Where a run's units execute (top-level keys of ``pipeline.toml``); never part of a key."""

    executor: Literal["local", "ray"] = "local"
    ray_address: str | None = None
    """``host:port`` of a running Ray cluster (``ray start --head``); ``None`` starts one here."""


_RUN_KEYS = tuple(f.name for f in dataclasses.fields(RunSettings))


def run_settings(config_file: Path | None, executor: str | None = None, ray_address: str | None = None) -> RunSettings:
    """The file's top-level run settings, then the command line's (``None`` keeps the file's).
    A ``ray_address`` with the local executor is refused where it is given (it would be ignored)."""
    hints = typing.get_type_hints(RunSettings)
    settings = RunSettings()
    layers = []
    if config_file is not None:
        layers.append((str(config_file), {k: v for k, v in _read_toml(config_file).items() if k in _RUN_KEYS}))
    layers.append(("--executor/--ray-address", {"executor": executor, "ray_address": ray_address}))
    for where, values in layers:
        given = {k: _coerce(v, hints[k], f"{where}: {k}") for k, v in values.items() if v is not None}
        settings = dataclasses.replace(settings, **given)
        if "ray_address" in given and settings.executor != "ray":
            raise ConfigError(
                f'{where}: ray_address is set but the executor is {settings.executor!r}; use executor "ray"'
            )
    return settings


def _suggest(name: str, choices: list[str]) -> str:
    close = difflib.get_close_matches(name, choices, n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else f" (valid: {', '.join(sorted(choices))})"


def parse_override(text: str) -> tuple[str, str, Any]:
    """``"stage.param=value"`` -> (stage, param, value); the value is read as a TOML literal,
    falling back to a plain string (so ``--set ingest.source=lafan`` needs no quotes)."""
    key, sep, raw = text.partition("=")
    stage, dot, param = key.strip().partition(".")
    if not sep or not dot or not stage or not param:
        raise ConfigError(f"--set expects stage.param=value, got {text!r}")
    return stage, param, _toml_literal(raw.strip())


def _toml_literal(text: str) -> Any:
    """``text`` read as a TOML value (``3``, ``0.5``, ``true``, ``["a"]``), else the plain string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None or (type(None) in args and isinstance(value, str) and value.lower() in ("none", "")):
            if type(None) in args:
                return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, option, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: {value!r} matches none of {args}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if origin is tuple:
        if isinstance(value, str):  # "g1,t1" or "0.25,0.5": each item read like a --set value
            value = [_toml_literal(v.strip()) for v in value.split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        item_type = args[0] if args else Any
        return tuple(_coerce(v, item_type, f"{where}[{i}]") for i, v in enumerate(value))
    if annotation is Any:
        return value
    if annotation is bool:
        if isinstance(value, bool):
            return value
    elif annotation is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif annotation is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ConfigError(f"{where}: expected a finite float, got {value!r}")
            return float(value)
    elif annotation is str:
        if isinstance(value, str):
            return value
    else:
        raise ConfigError(f"{where}: unsupported parameter type {annotation!r}")
    raise ConfigError(f"{where}: expected {annotation.__name__}, got {value!r}")


def build_params(params_type: type[Params], values: Mapping[str, Any], stage: str) -> Params:
    """A ``params_type`` instance from defaults plus ``values``, validated against the annotations."""
    hints = typing.get_type_hints(params_type)
    fields = {f.name: f for f in dataclasses.fields(params_type)}
    coerced = {}
    for name, value in values.items():
        if name not in fields:
            raise ConfigError(f"unknown parameter {stage}.{name}{_suggest(name, list(fields))}")
        coerced[name] = _coerce(value, hints[name], f"{stage}.{name}")
    try:
        return params_type(**coerced)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid parameters for stage {stage!r}: {exc}") from None


def load_config_file(path: Path) -> dict[str, dict[str, Any]]:
    """The ``[stage]`` tables of a configuration file (its top-level run settings left out)."""
    data = _read_toml(path)
    for stage, table in data.items():
        if not isinstance(table, dict) and stage not in _RUN_KEYS:
            raise ConfigError(
                f"{path}: top-level key {stage!r} must be a [stage] table (top-level settings: {', '.join(_RUN_KEYS)})"
            )
    return {stage: table for stage, table in data.items() if isinstance(table, dict)}


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"configuration file {path} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"configuration file {path} is a folder, not a TOML file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"configuration file {path} cannot be read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return data


def resolve_params(
    graph: StageGraph,
    config_file: Path | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Params]:
    """Parameters of every stage in ``graph``.

    Args:
        config_file: TOML file; ``None`` means defaults only.
        overrides: ``{"stage.param": value}`` (values already parsed) applied last.
    """
    layered: dict[str, dict[str, Any]] = {name: {} for name in graph.names}
    sources: list[tuple[str, dict[str, dict[str, Any]]]] = []
    if config_file is not None:
        sources.append((str(config_file), load_config_file(config_file)))
    if overrides:
        from_set: dict[str, dict[str, Any]] = {}
        for dotted, value in overrides.items():
            stage, _, param = dotted.partition(".")
            if not param:
                raise ConfigError(f"override {dotted!r} must be stage.param")
            from_set.setdefault(stage, {})[param] = value
        sources.append(("--set", from_set))
    for origin, tables in sources:
        for stage, table in tables.items():
            if stage not in layered:
                raise ConfigError(f"{origin}: unknown stage {stage!r}{_suggest(stage, list(graph.names))}")
            layered[stage].update(table)
    return {name: build_params(graph[name].Params, layered[name], name) for name in graph.names}


def params_to_toml(params: Mapping[str, Params]) -> str:
    """The resolved configuration as TOML (``pipeline config``)."""
    lines: list[str] = []
    for stage, p in params.items():
        values = p.to_json()
        if not values:
            continue
        lines.append(f"[{stage}]")
        for name, value in values.items():
            lines.append(f"{name} = {_toml_value(value)}" if value is not None else f"# {name} = (unset)")
        lines.append("")
    return "\n".join(lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)
