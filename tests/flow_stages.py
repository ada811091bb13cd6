"""A test graph for the flow stage: ingest, align and label stand-ins that publish the synthetic
encoder corpus (real ``catalog.json``, ``canonical.mcap`` and ``labels.mcap`` files through the
toolkit's writers, under LAFAN1-style clip names), followed by the real :class:`FlowStage`."""

from __future__ import annotations

import json

import numpy as np

from crossbfm.bfm.labels_io import write_latent_labels
from crossbfm.datasets.canonical import write_canonical
from crossbfm.datasets.human_mcap import frame_log_time_ns
from crossbfm.encoder.synthetic import synthetic_corpus
from crossbfm.pipeline.stage import Stage, UnitSpec, unit_name
from crossbfm.stages.align import CANONICAL_FILE
from crossbfm.stages.flow import FlowStage
from crossbfm.stages.label import LABELS_FILE

FPS = 30.0
_CORPUS = synthetic_corpus(("g1",), train_clips=4, validation_clips=2, frames=160)
NAMES = {
    old: f"{mode}{take}_subject1"
    for old, (mode, take) in zip(
        _CORPUS.labels, [("walk", 1), ("run", 1), ("walk", 2), ("run", 2), ("walk", 3), ("run", 3)], strict=True
    )
}
TRAIN = tuple(NAMES[c] for c in _CORPUS.train_clips)
VALIDATION = tuple(NAMES[c] for c in _CORPUS.validation_clips)
LATENTS = {NAMES[c]: z for c, z in _CORPUS.labels.items()}
MOTION = {NAMES[c]: x for c, x in _CORPUS.features["g1"].items()}


class SyntheticIngest(Stage):
    name = "ingest"

    def run_unit(self, ctx, unit, out_dir):
        return {}

    def finalize(self, ctx, units, out_dir):
        rows = [{"clip": c, "split": "train", "fps": FPS} for c in TRAIN]
        rows += [{"clip": c, "split": "validation", "fps": FPS} for c in VALIDATION]
        (out_dir / "catalog.json").write_text(json.dumps(rows))
        return {}


class SyntheticAlign(Stage):
    name = "align"
    inputs = ("ingest",)

    def units(self, ctx):
        return [UnitSpec(unit_name(c, "g1")) for c in TRAIN + VALIDATION]

    def run_unit(self, ctx, unit, out_dir):
        clip = unit.name.partition("__")[0]
        times_ns = frame_log_time_ns(np.arange(len(MOTION[clip])), FPS)
        write_canonical(out_dir / CANONICAL_FILE, MOTION[clip], times_ns, {"robot": "g1"})
        return {}


class SyntheticLabel(Stage):
    name = "label"
    inputs = ("ingest",)

    def units(self, ctx):
        return [UnitSpec(c) for c in TRAIN + VALIDATION]

    def run_unit(self, ctx, unit, out_dir):
        write_latent_labels(out_dir / LABELS_FILE, LATENTS[unit.name], FPS, {"clip": unit.name})
        return {}


STAGES = (SyntheticIngest, SyntheticAlign, SyntheticLabel, FlowStage)
