"""Ingest stage: BVH (a LAFAN1 folder, or the embedded synthetic corpus) -> one human-motion MCAP per clip.

Units: one per clip, named after the clip, each writing ``human.mcap``
(:mod:`crossbfm.datasets.human_mcap`). ``finalize`` writes ``catalog.json``: every clip's behaviour,
take, subject, fps, frames, duration, source file and sha256, and its train/validation split
(by whole clips, ``split_quota`` / ``split_seed``). Later stages take clip lists and splits from
``catalog.json`` (:func:`crossbfm.datasets.catalog.read_catalog`), not from unit names: with
``on_error = "skip"`` a bad file is a unit that writes only ``skipped.json`` and is listed under
``skipped`` in the stage metrics.

A bad file is one that does not parse, or one the retargeter cannot use
(:func:`crossbfm.retarget.requirements.check_retargetable`: a skeleton without the LAFAN1 joint
names, too few frames). ``on_error`` only decides what a bad file does to the stage, so it stays
out of unit keys: switching it never re-runs a good clip. With ``"fail"`` a bad clip's unit
fails; a skipped record of it (from a run with ``"skip"``) fails ``finalize`` instead.

Synthetic source: the corpus is generated once, in the stage's *shared unit*, which writes every
clip as a BVH file; each clip unit then reads its BVH exactly like a LAFAN1 file. Generation is one
fast pass (seconds), its BVH files become inspectable, hashed artifacts, and the per-clip path
(parse, FK, MCAP) is the same for both sources. The shared unit always writes the whole corpus
(its content depends only on ``duration_s``, ``clips_per_behaviour`` and ``seed``); ``clips`` then picks units. LAFAN source: each unit's fingerprint is its
file's sha256, so editing one file re-runs one unit.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from crossbfm.datasets.catalog import ClipInfo, parse_clip_name, parse_quota, split_clips
from crossbfm.errors import ConfigError, CrossBFMError, InputError
from crossbfm.pipeline.stage import JSONValue, Params, Stage, StageContext, UnitRecord, UnitSpec

CORPUS_UNIT = "synthetic_corpus"
MOTION_FILE = "human.mcap"
"""File name of every clip unit's human motion (:mod:`crossbfm.datasets.human_mcap`)."""
SKIPPED_FILE = "skipped.json"
CATALOG_FILE = "catalog.json"


@dataclass(frozen=True, kw_only=True)
class IngestParams(Params):
    source: Literal["synthetic", "lafan"] = "synthetic"
    lafan_dir: str = ""
    """Folder searched recursively for ``*.bvh`` when ``source = "lafan"``."""
    clips: tuple[str, ...] = ()
    """Clip filter: names or shell patterns (``walk*``); empty keeps every clip."""
    duration_s: float = 630.0
    """Total length of the synthetic corpus [s], shared equally by its clips."""
    clips_per_behaviour: int = 3
    seed: int = 0
    split_quota: str = "*:1"
    """Validation clips per behaviour, e.g. ``walk:3,*:1``."""
    split_seed: int = 0
    on_error: Literal["fail", "skip"] = "fail"


class IngestStage(Stage):
    name = "ingest"
    Params = IngestParams
    inputs = ()
    libraries = ("numpy", "scipy", "pyarrow", "mcap", "mcap-protobuf-support", "protobuf", "lz4")
    # Out of unit keys: the filter and the folder only choose units (file contents enter through the
    # sha256 fingerprint), the split only reaches finalize, the corpus settings reach clip units
    # through the shared unit's fingerprint. Changing the split re-runs finalize alone.
    unit_scoped_params = (
        "on_error",
        "clips",
        "lafan_dir",
        "split_quota",
        "split_seed",
        "duration_s",
        "clips_per_behaviour",
        "seed",
    )
    description = "BVH (LAFAN1 or the embedded synthetic corpus) -> human-motion MCAP"

    def validate(self, ctx: StageContext) -> None:
        params: IngestParams = ctx.params
        parse_quota(params.split_quota)
        if params.source == "synthetic":
            if not params.duration_s > 0 or params.clips_per_behaviour < 1:
                raise ConfigError(
                    f"ingest.duration_s must be > 0 and ingest.clips_per_behaviour >= 1, "
                    f"got {params.duration_s} and {params.clips_per_behaviour}"
                )
        elif not params.lafan_dir or not Path(params.lafan_dir).is_dir():
            raise ConfigError(
                f"ingest.lafan_dir {params.lafan_dir!r} is not a folder (needed by ingest.source = 'lafan')"
            )
        if not self._sources(params):
            raise ConfigError(f"ingest: no clip matches the filter {list(params.clips)} (source {params.source!r})")

    def _sources(self, params: IngestParams) -> dict[str, str]:
        """``{clip: file name}`` after the filter (synthetic: files the shared unit writes).

        Two LAFAN files with one clip name (``a/walk1_subject1.bvh``, ``b/walk1_subject1.bvh``) are
        ambiguous and always an error, whatever ``on_error`` says.
        """
        if params.source == "synthetic":
            found = {clip: f"{clip}.bvh" for clip, _, _ in self._corpus_config(params).clips()}
        else:
            root = Path(params.lafan_dir)
            found = {}
            for path in sorted(p for p in root.rglob("*") if p.suffix.lower() == ".bvh" and p.is_file()):
                rel = path.relative_to(root).as_posix()
                if path.stem in found:
                    raise InputError(f"{root}: duplicate clip name {path.stem!r}: {found[path.stem]} and {rel}")
                found[path.stem] = rel
        if params.clips:
            found = {c: f for c, f in found.items() if any(fnmatch.fnmatchcase(c, pat) for pat in params.clips)}
        return found

    @staticmethod
    def _corpus_config(params: IngestParams):  # -> SyntheticCorpusConfig
        from crossbfm.datasets.synthetic import SyntheticCorpusConfig

        return SyntheticCorpusConfig(
            duration_s=params.duration_s, clips_per_behaviour=params.clips_per_behaviour, seed=params.seed
        )

    def shared_unit(self, ctx: StageContext) -> UnitSpec | None:
        if ctx.params.source != "synthetic":
            return None
        params: IngestParams = ctx.params
        corpus = {
            "duration_s": params.duration_s,
            "clips_per_behaviour": params.clips_per_behaviour,
            "seed": params.seed,
        }
        return UnitSpec(CORPUS_UNIT, fingerprint=corpus, labels={"corpus": "synthetic"})

    def units(self, ctx: StageContext) -> Sequence[UnitSpec]:
        params: IngestParams = ctx.params
        specs = []
        for clip, rel in self._sources(params).items():
            fingerprint: dict[str, JSONValue] = {"file": rel}
            if params.source == "lafan":
                fingerprint["sha256"] = hashlib.sha256((Path(params.lafan_dir) / rel).read_bytes()).hexdigest()
            specs.append(UnitSpec(clip, fingerprint=fingerprint, labels={"clip": clip}))
        return specs

    def run_unit(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping[str, JSONValue]:
        params: IngestParams = ctx.params
        if unit.name == CORPUS_UNIT:
            from crossbfm.datasets.synthetic import write_corpus

            paths = write_corpus(self._corpus_config(params), out_dir)
            return {"clips": len(paths), "duration_s": params.duration_s}
        if params.source == "synthetic":
            path = Path(ctx.shared_dir) / unit.fingerprint["file"]
        else:
            path = Path(params.lafan_dir) / unit.fingerprint["file"]
        try:
            return self._ingest_clip(params, unit.name, path, unit.fingerprint["file"], out_dir)
        except CrossBFMError as exc:
            if params.on_error == "fail":
                raise
            (out_dir / SKIPPED_FILE).write_text(json.dumps({"clip": unit.name, "file": str(path), "error": str(exc)}))
            return {"skipped": True, "file": unit.fingerprint["file"], "error": str(exc)}

    @staticmethod
    def _ingest_clip(params: IngestParams, clip: str, path: Path, rel: str, out_dir: Path) -> dict[str, JSONValue]:
        from crossbfm.datasets.bvh import bvh_to_motion, parse_bvh
        from crossbfm.datasets.human_mcap import write_human_motion
        from crossbfm.retarget.requirements import check_retargetable

        try:
            data = path.read_bytes()
        except OSError as exc:
            raise InputError(f"{path}: cannot read BVH file: {exc.strerror}") from None
        bvh = parse_bvh(data, source=str(path))
        check_retargetable(bvh.joint_names, bvh.num_frames, str(path))
        motion = bvh_to_motion(bvh, clip)
        try:
            name = parse_clip_name(clip)
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None
        info = ClipInfo(
            clip=clip,
            behaviour=name.behaviour,
            take=name.take,
            subject=name.subject,
            fps=motion.fps,
            num_frames=motion.num_frames,
            duration_s=motion.duration_s,
            source=params.source,
            source_file=rel,
            source_sha256=hashlib.sha256(data).hexdigest(),
        )
        write_human_motion(out_dir / MOTION_FILE, motion, info)
        return {"skipped": False, "info": info.to_json()}

    def finalize(self, ctx: StageContext, units: Mapping[str, UnitRecord], out_dir: Path) -> Mapping[str, JSONValue]:
        params: IngestParams = ctx.params
        infos = {}
        skipped = []
        for name in sorted(units):
            metrics = units[name].metrics
            if name == CORPUS_UNIT:
                continue
            if metrics.get("skipped"):
                skipped.append({"clip": name, "file": metrics["file"], "error": metrics["error"]})
            else:
                infos[name] = ClipInfo.from_json(metrics["info"])
        if skipped and params.on_error == "fail":  # skipped by an earlier run with on_error = "skip"
            lines = "\n".join(f"  [clip={s['clip']}] {s['error']}" for s in skipped)
            raise InputError(
                f"ingest: {len(skipped)} of {len(units) - (CORPUS_UNIT in units)} clips cannot be used "
                f"(ingest.on_error = 'fail'; 'skip' leaves them out):\n{lines}"
            )
        split = split_clips(infos, params.split_quota, params.split_seed)
        rows = [{**info.to_json(), "split": split[clip]} for clip, info in infos.items()]
        catalog = {
            "source": params.source,
            "split_quota": params.split_quota,
            "split_seed": params.split_seed,
            "clips": rows,
            "skipped": skipped,
        }
        (out_dir / CATALOG_FILE).write_text(json.dumps(catalog, indent=1, sort_keys=True) + "\n")
        return {
            "clips": len(rows),
            "frames": sum(info.num_frames for info in infos.values()),
            "duration_s": round(sum(info.duration_s for info in infos.values()), 6),
            "train_clips": sum(1 for s in split.values() if s == "train"),
            "validation_clips": sum(1 for s in split.values() if s == "validation"),
            "behaviours": sorted({info.behaviour for info in infos.values()}),
            "skipped": skipped,
        }
