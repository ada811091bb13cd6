"""Sweep stage: the retarget-corruption ablation (issue 8), one content-hashed unit per grid point.

Not part of the default graph: it runs in :data:`crossbfm.sweeps.graph.SWEEP_STAGES`
(``pipeline sweep corruption``). One robot's canonical encoder input is corrupted (never the
labels; kinds and conventions in :mod:`crossbfm.sweeps.corruptions`) and scored on the validation
clips (:mod:`crossbfm.sweeps.evaluate`):

* ``regime = "deploy"``: the encoder stage's trained ``unified`` encoder is fed corrupted input;
* ``regime = "train"``: the encoder is retrained with the encoder stage's configuration on the
  corpus in which that robot is corrupted and the others are clean (each unit also writes its
  ``encoder.safetensors``). An interrupted training resumes from ``<workspace>/resume/sweep``.

Units: ``clean`` (the reference of the same regime) plus one per grid point (``bias__x2``,
``noise__0.05``, ``shift__4``, ``clip_offset__8``). The robot, the regime and the grid are
unit-scoped: each unit's fingerprint holds its full definition, so re-running reuses finished
points and adding a point runs only that point. Each unit writes ``point.json``; ``finalize``
writes ``corruption.csv``, ``corruption.md`` and ``corruption.png`` (:mod:`crossbfm.sweeps.report`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import Params, Stage, StageContext, UnitRecord, UnitSpec
from crossbfm.stages.encoder import read_split
from crossbfm.sweeps.corruptions import PAPER_BIAS_RMS_RAD, Corruption

ENCODER_VARIANT = "unified"
POINT_FILE = "point.json"


@dataclass(frozen=True, kw_only=True)
class SweepParams(Params):
    robot: str | None = None
    """The robot whose input is corrupted; ``None``: the first (sorted) robot of the unified encoder."""
    regime: Literal["deploy", "train"] = "deploy"
    bias: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0)
    """Per-joint bias multiples of ``bias_rms_rad``."""
    noise_rad: tuple[float, ...] = (0.01, 0.02, 0.05, 0.1)
    """Gaussian noise standard deviations [rad], per frame and joint."""
    shift_frames: tuple[int, ...] = (1, 2, 4, 8)
    """Constant timing offsets delta [frames] (input frame t = clean frame t + delta)."""
    clip_offset_frames: tuple[int, ...] = (1, 2, 4, 8)
    """Bounds k [frames] of the per-clip offsets drawn from U{-k..k}."""
    bias_rms_rad: float = PAPER_BIAS_RMS_RAD
    """RMS of the x1 bias vector over the robot's present joint slots (paper: 0.027 rad)."""
    max_phase_offset_frames: int = 12
    """Largest offset the phase scan tries [frames]; must cover the largest shift in the grid."""
    seed: int = 0


def grid_points(params: SweepParams) -> list[Corruption]:
    """``clean`` then every grid point, in parameter order (bias, noise, shift, clip offset)."""
    try:
        points = [Corruption("clean")]
        points += [Corruption("bias", m) for m in params.bias]
        points += [Corruption("noise", m) for m in params.noise_rad]
        points += [Corruption("shift", m) for m in params.shift_frames]
        points += [Corruption("clip_offset", m) for m in params.clip_offset_frames]
    except ValueError as error:
        raise ConfigError(f"sweep grid: {error}") from None
    names = [p.name for p in points]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ConfigError(f"sweep grid names points more than once: {repeated}")
    return points


class SweepStage(Stage):
    name = "sweep"
    Params = SweepParams
    inputs = ("ingest", "align", "label", "encoder")
    libraries = ("numpy", "torch", "safetensors", "mcap", "protobuf", "matplotlib")
    description = "retarget-corruption ablation of the encoder (deploy / train regime)"
    unit_scoped_params = ("robot", "regime", "bias", "noise_rad", "shift_frames", "clip_offset_frames", "bias_rms_rad")

    def validate(self, ctx: StageContext) -> None:
        p: SweepParams = ctx.params
        robot = self._robot(ctx)
        widest = max([abs(c.magnitude) for c in grid_points(p) if c.kind in ("shift", "clip_offset")], default=0)
        if widest > p.max_phase_offset_frames:
            raise ConfigError(
                f"sweep.max_phase_offset_frames={p.max_phase_offset_frames} cannot find the grid's largest "
                f"offset {widest:g} frames; raise it to at least {widest:g}"
            )
        if robot not in {n.rsplit("__", 1)[1] for n in ctx.input("align").unit_names}:
            raise InputError(f"sweep robot {robot!r} has no canonical frames in the align stage")
        catalog = ctx.input("ingest").file("catalog.json")
        if not read_split(catalog)[1]:
            raise InputError(f"{catalog}: the ingest split has no validation clips, which the corruption sweep scores")

    def units(self, ctx: StageContext) -> Sequence[UnitSpec]:
        p: SweepParams = ctx.params
        robot = self._robot(ctx)
        robots = (robot,) if p.regime == "deploy" else self._train_robots(ctx)
        align = tuple(n for n in ctx.input("align").unit_names if n.rsplit("__", 1)[1] in robots)
        specs = []
        for point in grid_points(p):
            fingerprint = {"robot": robot, "regime": p.regime, "kind": point.kind, "magnitude": point.magnitude}
            if point.kind == "bias":
                fingerprint["bias_rms_rad"] = p.bias_rms_rad
            specs.append(
                UnitSpec(
                    point.name,
                    reads={"ingest": None, "align": align, "label": None, "encoder": (ENCODER_VARIANT,)},
                    fingerprint=fingerprint,
                    labels={"robot": robot, "regime": p.regime, "corruption": point.name},
                )
            )
        return specs

    def run_unit(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping[str, object]:
        from crossbfm.determinism import DeterministicTorch
        from crossbfm.encoder.checkpoint import load_encoder, save_encoder
        from crossbfm.encoder.run import write_json
        from crossbfm.stages.encoder import encoder_configs, load_corpus
        from crossbfm.sweeps.evaluate import deploy_point, train_point

        p: SweepParams = ctx.params
        spec = unit.fingerprint
        corruption = Corruption(spec["kind"], spec["magnitude"])
        robot = spec["robot"]
        train_robots = self._train_robots(ctx)
        corpus, fps_hz = load_corpus(ctx, (robot,) if p.regime == "deploy" else train_robots)
        trained_with = encoder_params(ctx)
        model_config, train_config = encoder_configs(trained_with)
        common = dict(
            max_phase_offset=p.max_phase_offset_frames, seed=p.seed, fps_hz=fps_hz, bias_rms_rad=p.bias_rms_rad
        )
        with DeterministicTorch(trained_with.threads):  # the encoder stage's thread count: same bits
            if p.regime == "deploy":
                model = load_encoder(ctx.input("encoder").unit_dir(ENCODER_VARIANT) / "encoder.safetensors")
                metrics = deploy_point(
                    model, corpus, robot, corruption, context_frames=train_config.context_frames, **common
                )
            else:
                model, metrics = train_point(
                    corpus, robot, corruption, model_config=model_config, train_config=train_config,
                    train_robots=train_robots, run_dir=ctx.scratch_dir, progress=True, **common,
                )  # fmt: skip
                save_encoder(model, out_dir / "encoder.safetensors")
        metrics = {**spec, "corruption": unit.name, **metrics}
        write_json(metrics, out_dir / POINT_FILE)
        return metrics

    def finalize(self, ctx: StageContext, units: Mapping[str, UnitRecord], out_dir: Path) -> Mapping[str, object]:
        from crossbfm.sweeps.report import sweep_rows, write_plot, write_table_csv, write_table_markdown

        rows = sweep_rows([dict(record.metrics) for record in units.values()])
        write_table_csv(rows, out_dir / "corruption.csv")
        write_table_markdown(rows, out_dir / "corruption.md")
        write_plot(rows, out_dir / "corruption.png")
        clean = rows[0]
        return {
            "robot": clean["robot"],
            "regime": clean["regime"],
            "alignment_clean": clean["alignment"],
            "alignment_random": clean["alignment_random"],
            "points": {
                r["corruption"]: {
                    k: r[k] for k in ("alignment", "phase_offset_frames", "phase_cosine", "gap_remaining")
                }
                for r in rows
            },
        }

    def _train_robots(self, ctx: StageContext) -> tuple[str, ...]:
        """The robots the encoder stage's unified encoder was trained on."""
        encoder = ctx.input("encoder")
        try:
            return tuple(encoder.unit(ENCODER_VARIANT)["metrics"]["train_robots"])
        except KeyError:
            raise InputError(
                f"the sweep needs the encoder stage's {ENCODER_VARIANT!r} variant (encoder.unified = true); "
                f"encoder units: {encoder.unit_names}"
            ) from None

    def _robot(self, ctx: StageContext) -> str:
        robots = self._train_robots(ctx)
        robot = ctx.params.robot or sorted(robots)[0]
        if robot not in robots:
            raise ConfigError(f"sweep.robot {robot!r} is not one the unified encoder was trained on: {sorted(robots)}")
        return robot


def encoder_params(ctx: StageContext):
    """The encoder stage's parameters, rebuilt from its manifest (lists back to tuples)."""
    from crossbfm.stages.encoder import EncoderParams

    values = {k: tuple(v) if isinstance(v, list) else v for k, v in ctx.input("encoder").params.items()}
    return EncoderParams(**values)


