"""Build a versioned dataset release from the store's current entries.

Layout of ``<out>/<NAME>/`` (``<out>/manifests/NAME.json`` lists every file with its hash)::

    README.md                          data card (contents, robots, frames, splits, metrics, rebuild)
    pipeline.toml                      the parameters of every stage used (rebuild with --config)
    catalog.json, splits.json          the ingest catalog and {"train": [...], "validation": [...]}
    metrics.json                       {"retarget_units": quality per clip x robot, "stages": stage metrics}
    robots/<robot>.toml                the robot configs used
    corpus/<clip>/human.mcap           ingested human motion
    corpus/<clip>/labels.mcap          G1 source latents z* per frame (label stage)
    corpus/<clip>/<robot>/motion.mcap  retargeted motion on the clip's timeline
    corpus/<clip>/<robot>/canonical.mcap  163-d canonical frames (align stage)
    motions/<clip>/<robot>.npz         mjlab / BeyondMimic layout + latent at ``npz_rate_hz`` (:mod:`motion_npz`)

ingest, retarget and align must be built for the current configuration; label adds the latents
(and the NPZ ``latent`` field) and encoder its metrics, when built. The NPZ motions are the
tracker's reference motions (:func:`~crossbfm.datasets.reference_motion.resample_motion`) at
:attr:`ReleaseParams.npz_rate_hz`, the control rate of the consumer: mjlab's motion loader plays
one row per control step and ignores ``fps``. The release is assembled in a temporary folder and
renamed into place; the manifest is written last.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crossbfm.datasets.reference_motion import DEFAULT_RATE_HZ
from crossbfm.errors import ConfigError
from crossbfm.pipeline.fingerprint import library_versions
from crossbfm.pipeline.stage import StageEntry, unit_name
from crossbfm.release.licences import model_licence, source_licence
from crossbfm.release.manifest import FORMAT, file_records, write_manifest

REQUIRED_STAGES = ("ingest", "retarget", "align")
OPTIONAL_STAGES = ("label", "encoder")
LIBRARIES = (
    "crossbfm",
    "numpy",
    "mujoco",
    "mink",
    "placo",
    "mcap",
    "mcap-protobuf-support",
    "protobuf",
    "torch",
    "safetensors",
)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass(frozen=True)
class ReleaseParams:
    """Parameters of the release build itself (each stage's own are in its entry); the manifest's
    ``release`` record, ``release.npz_rate_hz`` etc.

    Attributes:
        npz_rate_hz: Rate [Hz] of ``motions/<clip>/<robot>.npz``: the consumer's control rate
            (mjlab / BeyondMimic step at 50 Hz and play one motion row per step).
    """

    npz_rate_hz: float = DEFAULT_RATE_HZ

    def __post_init__(self) -> None:
        rate = self.npz_rate_hz
        if isinstance(rate, bool) or not isinstance(rate, int | float) or not (math.isfinite(rate) and rate > 0):
            raise ConfigError(f"release.npz_rate_hz must be a positive rate in Hz (mjlab: 50.0), got {rate!r}")

    def record(self) -> dict[str, float]:
        """The manifest's ``release`` record."""
        return {"npz_rate_hz": float(self.npz_rate_hz)}


@dataclass(frozen=True)
class ReleaseResult:
    name: str
    release_dir: Path
    manifest_path: Path
    files: int
    bytes: int
    clips: tuple[str, ...]
    robots: tuple[str, ...]
    frames: int


def _entries(pipeline) -> dict[str, StageEntry]:
    entries = {}
    for stage in REQUIRED_STAGES + OPTIONAL_STAGES:
        entry = pipeline.entry(stage) if pipeline.graph[stage].implemented else None
        if entry is None and stage in REQUIRED_STAGES:
            raise ConfigError(
                f"a release needs the {stage!r} stage built for this configuration: run `pipeline run --until {stage}` first"
            )
        if entry is not None:
            entries[stage] = entry
    return entries


def _pairs(align: StageEntry) -> tuple[list[str], list[str]]:
    """Clips and robots of the align stage, in unit order; every clip must have every robot."""
    pairs = [name.rsplit("__", 1) for name in align.unit_names if "__" in name]
    clips = list(dict.fromkeys(c for c, _ in pairs))
    robots = list(dict.fromkeys(r for _, r in pairs))
    have = {tuple(p) for p in pairs}
    missing = [unit_name(c, r) for c in clips for r in robots if (c, r) not in have]
    if missing:
        raise ConfigError(f"align stage lacks clip x robot units {missing}; a release needs every robot on every clip")
    return clips, robots


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)


def _write_json(path: Path, value: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=1, sort_keys=True, allow_nan=False) + "\n")


def _export_motions(
    entries: dict[str, StageEntry], clips: list[str], robots: list[str], folder: Path, npz_rate_hz: float
) -> tuple[int, int]:
    """Copy the MCAP corpus and write the NPZ motions at ``npz_rate_hz``; return the frames per
    robot (summed over clips) of the corpus and of the NPZ motions."""
    from rich.progress import track

    from crossbfm.bfm.labels_io import read_latent_labels
    from crossbfm.datasets.reference_motion import resample_motion
    from crossbfm.datasets.robot_motion import read_robot_motion
    from crossbfm.release.motion_npz import write_npz
    from crossbfm.robots import compile_robot
    from crossbfm.stages.align import CANONICAL_FILE
    from crossbfm.stages.ingest import MOTION_FILE as HUMAN_FILE
    from crossbfm.stages.label import LABELS_FILE
    from crossbfm.stages.retarget import MOTION_FILE, recorded_robot

    models = {robot: compile_robot(recorded_robot(entries["retarget"], robot)) for robot in robots}
    frames = npz_frames = 0
    for clip in track(clips, description="release: clips", transient=True):
        _copy(entries["ingest"].unit_dir(clip) / HUMAN_FILE, folder / "corpus" / clip / HUMAN_FILE)
        latent = None
        if "label" in entries:
            labels = entries["label"].unit_dir(clip) / LABELS_FILE
            _copy(labels, folder / "corpus" / clip / LABELS_FILE)
            latent = read_latent_labels(labels)
        for robot in robots:
            unit = unit_name(clip, robot)
            motion_path = entries["retarget"].unit_dir(unit) / MOTION_FILE
            _copy(motion_path, folder / "corpus" / clip / robot / MOTION_FILE)
            _copy(entries["align"].unit_dir(unit) / CANONICAL_FILE, folder / "corpus" / clip / robot / CANONICAL_FILE)
            motion = read_robot_motion(motion_path)
            reference = resample_motion(models[robot], motion, latent, npz_rate_hz, where=str(motion_path))
            (folder / "motions" / clip).mkdir(parents=True, exist_ok=True)
            write_npz(folder / "motions" / clip / f"{robot}.npz", reference.npz_arrays())
        frames += motion.num_frames
        npz_frames += reference.num_frames
    return frames, npz_frames


def _stage_records(entries: dict[str, StageEntry]) -> dict[str, Any]:
    return {
        stage: {"key": e.key, "params": e.params, "code": e.manifest["code"], "libraries": e.manifest["libraries"]}
        for stage, e in entries.items()
    }


def _metrics(entries: dict[str, StageEntry], clips: list[str], robots: list[str]) -> dict[str, Any]:
    retarget = entries["retarget"]
    per_unit = {unit_name(c, r): dict(retarget.unit(unit_name(c, r))["metrics"]) for c in clips for r in robots}
    return {"retarget_units": per_unit, "stages": {stage: dict(e.metrics) for stage, e in entries.items()}}


def build_release(
    pipeline, name: str, out_dir: Path, manifest_dir: Path | None = None, params: ReleaseParams = ReleaseParams()
) -> ReleaseResult:
    """Write ``out_dir/name/`` and ``manifest_dir/name.json`` (default ``out_dir/manifests``) from
    ``pipeline``'s current entries. The CLI puts manifests in the repository's ``manifests/``."""
    from crossbfm.datasets.catalog import read_catalog
    from crossbfm.pipeline.config import params_to_toml
    from crossbfm.release.card import CONFIG_FILE, data_card
    from crossbfm.stages.ingest import CATALOG_FILE
    from crossbfm.stages.retarget import recorded_robot

    if not _NAME.match(name):
        raise ConfigError(f"release name {name!r} must be letters, digits, '.', '_' or '-' (e.g. crossbfm-v1)")
    entries = _entries(pipeline)
    clips, robots = _pairs(entries["align"])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f".{name}.{uuid.uuid4().hex[:12]}.tmp"
    tmp.mkdir()
    try:
        catalog_path = entries["ingest"].file(CATALOG_FILE)
        _copy(catalog_path, tmp / "catalog.json")
        catalog = read_catalog(catalog_path)
        splits = {s: [c for c in clips if catalog[c].split == s] for s in ("train", "validation")}
        _write_json(tmp / "splits.json", splits)
        metrics = _metrics(entries, clips, robots)
        _write_json(tmp / "metrics.json", metrics)
        configs = {robot: recorded_robot(entries["retarget"], robot) for robot in robots}
        for robot, config in configs.items():
            _copy(config.source, tmp / "robots" / f"{robot}.toml")
        (tmp / CONFIG_FILE).write_text(params_to_toml({stage: pipeline.params[stage] for stage in entries}))
        frames, npz_frames = _export_motions(entries, clips, robots, tmp, params.npz_rate_hz)
        robot_notes = {
            robot: {**config.fingerprint(), **model_licence(config.resolved_model_path, config.menagerie)}
            for robot, config in configs.items()
        }
        source = str(entries["ingest"].params.get("source", "synthetic"))
        summary = {
            "clips": len(clips),
            "robots": robots,
            "frames_per_robot": frames,
            "splits": {s: len(v) for s, v in splits.items()},
            "latents": "label" in entries,
            "npz_frames_per_robot": npz_frames,
        }
        stages = _stage_records(entries)
        (tmp / "README.md").write_text(
            data_card(name, summary, stages, metrics, robot_notes, source_licence(source), splits, params.npz_rate_hz)
        )
        files = file_records(tmp)
        manifest = {
            "format": FORMAT,
            "name": name,
            "summary": summary,
            "release": params.record(),
            "files": files,
            "stages": stages,
            "libraries": library_versions(LIBRARIES),
            "licences": {"motion_source": source_licence(source), "robots": robot_notes},
        }
        final = out_dir / name
        if final.exists():
            trash = out_dir / f".{name}.{uuid.uuid4().hex[:12]}.old"
            final.rename(trash)
            shutil.rmtree(trash)
        tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    manifest_path = (manifest_dir if manifest_dir is not None else out_dir / "manifests") / f"{name}.json"
    write_manifest(manifest_path, manifest)
    return ReleaseResult(
        name, final, manifest_path, len(files), sum(f["bytes"] for f in files), tuple(clips), tuple(robots), frames
    )
