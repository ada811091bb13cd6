"""Clip catalog: names -> behaviour/take/subject, and deterministic train/validation splits by whole clips.

LAFAN1 names clips ``<behaviour><take>_subject<subject>`` (``dance1_subject2`` -> dance, 1, 2); the
synthetic corpus follows the same pattern. A split quota such as ``"walk:3,*:1"`` says how many clips
of each behaviour go to validation (``*`` = every behaviour not named); a behaviour always keeps at
least one training clip. Which clips are chosen depends only on the seed, the behaviour and its clip
names, so filtering out another behaviour never reshuffles this one.
"""

from __future__ import annotations

import json
import re
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from crossbfm.errors import ConfigError, InputError

SPLITS = ("train", "validation")
_CLIP_RE = re.compile(r"^(?P<behaviour>[A-Za-z]+?)(?P<take>\d+)_subject(?P<subject>\d+)$")


@dataclass(frozen=True)
class ClipName:
    behaviour: str
    take: int
    subject: int


def parse_clip_name(clip: str) -> ClipName:
    """``dance1_subject2`` -> ``ClipName("dance", 1, 2)``; other names raise :class:`InputError`."""
    match = _CLIP_RE.match(clip)
    if match is None:
        raise InputError(
            f"clip {clip!r}: name must look like '<behaviour><take>_subject<subject>' (e.g. walk1_subject1)"
        )
    return ClipName(match["behaviour"], int(match["take"]), int(match["subject"]))


def parse_quota(quota: str) -> dict[str, int]:
    """``"walk:3,*:1"`` -> ``{"walk": 3, "*": 1}`` (validation clips per behaviour)."""
    result: dict[str, int] = {}
    for item in filter(None, (part.strip() for part in quota.split(","))):
        behaviour, sep, count = item.partition(":")
        if not sep or not count.strip().isdigit() or not behaviour.strip():
            raise ConfigError(f"split quota item {item!r} in {quota!r} must be '<behaviour>:<count>' or '*:<count>'")
        result[behaviour.strip()] = int(count)
    return result


def split_clips(clips: Iterable[str], quota: str, seed: int) -> dict[str, str]:
    """``{clip: "train" | "validation"}`` for every clip, by the quota, deterministic in ``seed``."""
    import numpy as np  # here, not at the top: planning a run imports this module

    counts = parse_quota(quota)
    by_behaviour: dict[str, list[str]] = {}
    for clip in sorted(set(clips)):
        by_behaviour.setdefault(parse_clip_name(clip).behaviour, []).append(clip)
    split = {}
    for behaviour, names in by_behaviour.items():
        wanted = counts.get(behaviour, counts.get("*", 0))
        num_validation = min(wanted, len(names) - 1)
        rng = np.random.default_rng([seed, zlib.crc32(behaviour.encode())])
        chosen = {names[i] for i in rng.permutation(len(names))[:num_validation]}
        for name in names:
            split[name] = "validation" if name in chosen else "train"
    return split


@dataclass(frozen=True)
class ClipInfo:
    """What is known about one clip on its own (the ingest catalog adds its ``split``)."""

    clip: str
    behaviour: str
    take: int
    subject: int
    fps: float
    num_frames: int
    duration_s: float
    source: str  # "synthetic" | "lafan"
    source_file: str  # file name relative to the source folder
    source_sha256: str

    def to_json(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, data: Mapping) -> ClipInfo:
        return cls(**{k: data[k] for k in cls.__dataclass_fields__})


@dataclass(frozen=True)
class CatalogEntry:
    info: ClipInfo
    split: str  # "train" | "validation"


def read_catalog(path: str | Path) -> dict[str, CatalogEntry]:
    """``{clip: CatalogEntry}`` from an ingest ``catalog.json``, in catalog order."""
    try:
        data = json.loads(Path(path).read_text())
        return {row["clip"]: CatalogEntry(ClipInfo.from_json(row), row["split"]) for row in data["clips"]}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a readable ingest catalog: {exc}") from None


def clips_in_split(path: str | Path, split: str) -> list[str]:
    """Clip names of one split (``train`` / ``validation``) of an ingest catalog."""
    if split not in SPLITS:
        raise ConfigError(f"split {split!r} not in {SPLITS}")
    return [clip for clip, entry in read_catalog(path).items() if entry.split == split]
