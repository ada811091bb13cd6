"""Encoder stage: distil the G1 latent labels into one cross-embodiment encoder (and its variants).

Inputs: the ingest split (``catalog.json``), every robot's canonical 163-d frames (align units
``clip__robot``) and the per-clip G1 latents (label units ``clip``). One unit per variant
(``unified``, ``per_robot__<robot>``, ``loro__<robot>``, ``fraction__<f>``, ``width__<H>``,
``bidirectional``; see :mod:`crossbfm.encoder.variants`), so the engine caches each one and adding a
variant trains only that one. Each unit writes ``encoder.safetensors``, ``curves.mcap`` and
``metrics.json``; ``finalize`` writes ``variants.json`` and ``variants.md``: one row per variant,
one per variant and robot (with the random-latent baseline), and the columns that compare variants,
computed from the stored units and the corpus (:mod:`crossbfm.encoder.ablations`), never by
retraining: per-robot encoders' cross-encoder agreement beside the unified agreement, each
leave-one-robot-out variant's held-out robot on its own, and data scaling with its step budget.

Budget: the embedded default trains ``epochs=20`` (a few CPU minutes on the default corpus);
the paper's budget is ``epochs=400`` (``--set encoder.epochs=400``, best on a GPU).
An interrupted unit resumes from its per-epoch checkpoint in the engine's per-unit scratch folder.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import (
    Params,
    Stage,
    StageContext,
    UnitRecord,
    UnitResources,
    UnitSpec,
    unit_name,
)

if TYPE_CHECKING:
    from crossbfm.encoder.dataset import EncoderCorpus
    from crossbfm.encoder.model import EncoderConfig
    from crossbfm.encoder.train import TrainConfig
    from crossbfm.encoder.variants import VariantSpec
    from crossbfm.pipeline.stage import StageEntry

VARIANT_PARAMS = (
    "robots",
    "unified",
    "per_robot",
    "per_robot_hidden",
    "leave_one_robot_out",
    "data_fractions",
    "widths",
    "bidirectional",
    "fraction_budget",
)
TABLE_KEYS = ("alignment", "agreement", "alignment_random", "agreement_random")
SUMMARY_KEYS = tuple(f"{k}_mean" for k in TABLE_KEYS)


@dataclass(frozen=True, kw_only=True)
class EncoderParams(Params):
    hidden: int = 256
    layers: int = 4
    heads: int = 8
    epochs: int = 20
    """Small CPU budget; the paper trains 400 epochs."""
    batch_windows: int = 22
    window_frames: int = 64
    context_frames: int = 64
    """Frames of history at inference (validation, streaming): the training window by default."""
    learning_rate: float = 2e-4
    weight_decay: float = 1e-4
    grad_clip_norm: float = 1.0
    validate_every_epochs: int = 5
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: int = 2
    """CPU threads for training and inference; results are byte-identical for equal values."""
    processes: int = 1
    """Data-parallel training processes per variant (torchrun; gloo on CPU, NCCL with one GPU each).
    ``batch_windows`` is per process: N processes follow one with ``N x batch_windows``."""
    robots: tuple[str, ...] = ()
    """Robots to use (empty: every robot of the align stage)."""
    unified: bool = True
    per_robot: bool = False
    """Train one encoder per robot (on that robot alone) as well."""
    per_robot_hidden: int = 512
    """Width of the per-robot encoders: the paper's 512."""
    leave_one_robot_out: bool = False
    data_fractions: tuple[float, ...] = ()
    fraction_budget: Literal["steps", "epochs"] = "steps"
    """Data scaling: train each fraction to the full corpus's optimizer steps (``"steps"``) or
    for the same epochs over its fewer windows (``"epochs"``, which also cuts the budget)."""
    widths: tuple[int, ...] = ()
    bidirectional: bool = False


class EncoderStage(Stage):
    name = "encoder"
    Params = EncoderParams
    inputs = ("ingest", "align", "label")
    libraries = ("numpy", "torch", "safetensors", "mcap", "protobuf")
    description = "cross-embodiment encoder distillation (unified encoder + variants)"
    # These only choose which variants (units) exist; what a variant trains enters its unit key
    # through the fingerprint (robots, model shape, data fraction), so adding a variant trains it alone.
    unit_scoped_params = VARIANT_PARAMS

    def resources(self, params: EncoderParams) -> UnitResources:
        return UnitResources.training(params.threads, params.processes, params.device)

    def processes(self, params: EncoderParams) -> int:
        return params.processes

    def validate(self, ctx: StageContext) -> None:
        self._variants(ctx)
        encoder_configs(ctx.params)
        check_processes(ctx.params.processes, self.name)

    def units(self, ctx: StageContext) -> Sequence[UnitSpec]:
        align_units = ctx.input("align").unit_names
        specs = []
        for variant in self._variants(ctx):
            robots = set(variant.train_robots) | set(variant.eval_robots)
            reads = tuple(n for n in align_units if _split_align_unit(n)[1] in robots)
            specs.append(
                UnitSpec(
                    variant.name,
                    reads={"ingest": None, "align": reads, "label": None},
                    fingerprint=variant_fingerprint(variant),
                    labels={"variant": variant.name},
                )
            )
        return specs

    def run_unit(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping[str, object]:
        from crossbfm.determinism import DeterministicTorch
        from crossbfm.encoder.run import run_variant

        variant = next(v for v in self._variants(ctx) if v.name == unit.name)
        robots = sorted(set(variant.train_robots) | set(variant.eval_robots))
        corpus, fps_hz = load_corpus(ctx, robots)
        _, train_config = encoder_configs(ctx.params)
        # ctx.scratch_dir is keyed by the unit key: an interrupted unit resumes from its last epoch
        with DeterministicTorch(ctx.params.threads):
            return run_variant(
                corpus, variant, train_config, scratch_dir=ctx.scratch_dir, out_dir=out_dir, fps_hz=fps_hz, progress=True
            )

    def finalize(self, ctx: StageContext, units: Mapping[str, UnitRecord], out_dir: Path) -> Mapping[str, object]:
        from crossbfm.encoder.ablations import variants_markdown
        from crossbfm.encoder.run import write_json

        rows = {name: dict(record.metrics) for name, record in units.items()}
        comparisons = variant_comparisons(ctx, units)
        write_json({"variants": rows, **comparisons}, out_dir / "variants.json")
        (out_dir / "variants.md").write_text(variants_markdown(rows, comparisons))
        summary = {name: {k: m[k] for k in SUMMARY_KEYS if k in m} for name, m in rows.items()}
        main = rows.get("unified", {})
        metrics: dict[str, object] = {"variants": summary, **{k: main[k] for k in TABLE_KEYS if k in main}}
        if "per_robot_cross_encoder" in comparisons:
            metrics["per_robot_cross_agreement"] = comparisons["per_robot_cross_encoder"]["agreement"]
        if "held_out" in comparisons:
            kept = ("held_out_robot", "held_out_alignment", "retained", "nearest_training_robot")
            metrics["held_out"] = {name: {k: c[k] for k in kept} for name, c in comparisons["held_out"].items()}
        return metrics

    def _variants(self, ctx: StageContext) -> list[VariantSpec]:
        from crossbfm.encoder.variants import plan_variants

        p = ctx.params
        available = sorted({_split_align_unit(n)[1] for n in ctx.input("align").unit_names})
        if not available:
            raise InputError("the align stage has no clip x robot units to train the encoder on")
        unknown = sorted(set(p.robots) - set(available))
        if unknown:
            raise ConfigError(f"encoder.robots {unknown} are not in the align stage; robots there: {available}")
        model, _ = encoder_configs(p)
        return plan_variants(
            p.robots or available,
            model,
            unified=p.unified,
            per_robot_hidden=p.per_robot_hidden if p.per_robot else None,
            leave_one_robot_out=p.leave_one_robot_out,
            data_fractions=p.data_fractions,
            widths=p.widths,
            bidirectional=p.bidirectional,
            fraction_budget=p.fraction_budget,
        )


def variant_comparisons(ctx: StageContext, units: Mapping[str, UnitRecord]) -> dict[str, object]:
    """The columns that compare variants, from the units' stored metrics and encoders and the corpus.

    ``per_robot_cross_encoder``: with two or more per-robot variants, their cross-encoder tables
    (:func:`crossbfm.encoder.ablations.cross_encoder_tables`); ``held_out``: per leave-one-robot-out
    variant, :func:`crossbfm.encoder.ablations.held_out_columns`. Absent where those variants are.
    """
    from crossbfm.determinism import DeterministicTorch
    from crossbfm.encoder.ablations import cross_encoder_tables, held_out_columns, robot_morphology
    from crossbfm.encoder.checkpoint import load_encoder

    p: EncoderParams = ctx.params
    rows = {name: record.metrics for name, record in units.items()}
    per_robot = {rows[n]["train_robots"][0]: units[n] for n in rows if n.startswith("per_robot__")}
    held_out = [n for n in rows if "held_out_robots" in rows[n] and len(rows[n]["held_out_robots"]) == 1]
    if len(per_robot) < 2:
        per_robot = {}
    robots = sorted(set(per_robot) | {r for n in held_out for r in rows[n]["eval_robots"]})
    if not robots:
        return {}
    corpus, _ = load_corpus(ctx, robots)
    comparisons: dict[str, object] = {}
    if per_robot and corpus.validation_clips:
        models = {robot: load_encoder(_own_file(record, "encoder.safetensors")) for robot, record in per_robot.items()}
        with DeterministicTorch(p.threads):
            comparisons["per_robot_cross_encoder"] = cross_encoder_tables(
                models, corpus, context_frames=p.context_frames, seed=p.seed
            )
    if held_out:
        morphologies = {r: robot_morphology([corpus.features[r][c] for c in corpus.train_clips]) for r in robots}
        comparisons["held_out"] = {n: held_out_columns(rows[n], rows.get("unified"), morphologies) for n in held_out}
    return comparisons


def _own_file(record: UnitRecord, filename: str) -> Path:
    """``filename`` among the files a unit of this stage published."""
    if record.folder is None or not (record.folder / filename).is_file():
        raise InputError(f"encoder variant {record.name!r}: {filename} not found in its unit folder {record.folder}")
    return record.folder / filename


def encoder_configs(p: EncoderParams) -> tuple[EncoderConfig, TrainConfig]:
    """The model and training configurations the encoder parameters describe (the sweeps reuse them)."""
    from crossbfm.encoder.model import EncoderConfig
    from crossbfm.encoder.train import TrainConfig

    model = EncoderConfig(hidden=p.hidden, layers=p.layers, heads=p.heads)
    if p.context_frames > model.max_len or p.window_frames > model.max_len:
        raise ConfigError(f"encoder window/context frames must be <= max_len={model.max_len}")
    train = TrainConfig(
        epochs=p.epochs,
        batch_windows=p.batch_windows,
        window_frames=p.window_frames,
        learning_rate=p.learning_rate,
        weight_decay=p.weight_decay,
        grad_clip_norm=p.grad_clip_norm,
        validate_every_epochs=p.validate_every_epochs,
        context_frames=p.context_frames,
        seed=p.seed,
        device=p.device,
    )
    return model, train


def check_processes(processes: int, stage: str) -> None:
    if processes < 1:
        raise ConfigError(f"{stage}.processes={processes} must be >= 1 (1: train in one process)")


def _split_align_unit(name: str) -> tuple[str, str]:
    clip, sep, robot = name.partition("__")
    if not sep:
        raise InputError(f"align unit {name!r} is not named '<clip>__<robot>'")
    return clip, robot


def variant_fingerprint(variant: VariantSpec) -> dict[str, object]:
    """What a variant trains, beyond the stage's shared parameters."""
    return {
        "train_robots": list(variant.train_robots),
        "eval_robots": list(variant.eval_robots),
        "model": json.loads(variant.model.to_json()),
        "data_fraction": variant.data_fraction,
        "fraction_budget": variant.fraction_budget,
    }


def read_split(catalog_path: Path) -> tuple[tuple[str, ...], tuple[str, ...], float]:
    """(train clips, validation clips, fps) from the ingest ``catalog.json``.

    Accepts a list of :class:`crossbfm.datasets.catalog.ClipInfo` rows, ``{"clips": [rows]}`` or
    ``{clip: row}``; each row needs ``clip`` and ``split`` (and ``fps``, default 30).
    """
    try:
        data = json.loads(catalog_path.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"{catalog_path}: cannot read the ingest catalog ({error})") from error
    rows = data.get("clips", list(data.values())) if isinstance(data, dict) else data
    if not isinstance(rows, list) or not all(isinstance(r, dict) and "clip" in r and "split" in r for r in rows):
        raise InputError(f"{catalog_path}: expected a list of clip rows with 'clip' and 'split'")
    bad = [r["clip"] for r in rows if r["split"] not in ("train", "validation")]
    if bad:
        raise InputError(f"{catalog_path}: clips {bad} have a split other than 'train'/'validation'")
    fps = {float(r.get("fps", 30.0)) for r in rows}
    if len(fps) != 1:
        raise InputError(f"{catalog_path}: clips at several frame rates {sorted(fps)}; the encoder needs one")
    train = tuple(sorted(r["clip"] for r in rows if r["split"] == "train"))
    validation = tuple(sorted(r["clip"] for r in rows if r["split"] == "validation"))
    return train, validation, fps.pop()


def upstream_file(entry: StageEntry, unit: str, filename: str, what: str) -> Path:
    """``filename`` in the folder of an upstream unit."""
    try:
        path = entry.unit_dir(unit) / filename
    except KeyError:
        raise InputError(f"{what}: stage {entry.stage!r} has no unit {unit!r}") from None
    if not path.is_file():
        raise InputError(f"{what}: {path} is missing")
    return path


def load_corpus(ctx: StageContext, robots: Sequence[str]) -> tuple[EncoderCorpus, float]:
    """The encoder corpus of ``robots`` from the upstream entries, and the frame rate (Hz)."""
    from crossbfm.bfm.labels_io import read_latent_labels
    from crossbfm.datasets.canonical import read_canonical
    from crossbfm.encoder.dataset import EncoderCorpus
    from crossbfm.stages.align import CANONICAL_FILE
    from crossbfm.stages.label import LABELS_FILE

    train, validation, fps_hz = read_split(ctx.input("ingest").file("catalog.json"))
    align, label = ctx.input("align"), ctx.input("label")
    clips = train + validation
    labels = {c: read_latent_labels(upstream_file(label, c, LABELS_FILE, f"clip {c!r} labels")) for c in clips}
    features = {
        robot: {
            c: read_canonical(upstream_file(align, unit_name(c, robot), CANONICAL_FILE, f"clip {c!r} robot {robot!r}"))
            for c in clips
        }
        for robot in robots
    }
    corpus = EncoderCorpus(features=features, labels=labels, train_clips=train, validation_clips=validation)
    return corpus, fps_hz
