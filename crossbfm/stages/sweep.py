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
writes ``corruption.csv``, ``corruption_clips.csv`` (every clip's injected and recovered phase),
``corruption.md`` and ``corruption.png`` (:mod:`crossbfm.sweeps.report`).

Tracking columns: :class:`TrackingSweepStage` (graph :data:`crossbfm.sweeps.graph.SWEEP_TRACKING_STAGES`,
which ``pipeline sweep corruption`` picks when the workspace's tracker stage is up to date) also
reads the tracker stage and, in the deployment regime, adds one ``<point>__tracking`` unit per grid
point where the robot has a latent-conditioned tracker (:mod:`crossbfm.sweeps.tracking`; each writes
``tracking.json``). The grid points' own units are the same in both graphs, so switching reuses them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import Params, Stage, StageContext, UnitRecord, UnitSpec, unit_name
from crossbfm.stages.encoder import read_split
from crossbfm.sweeps.corruptions import PAPER_BIAS_RMS_RAD, Corruption

ENCODER_VARIANT = "unified"
POINT_FILE = "point.json"
TRACKING_FILE = "tracking.json"
TRACKING_SUFFIX = "__tracking"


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
    """Seeds the corruptions, the random-latent baselines and the tracking's held random direction."""
    tracking_device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the tracking rollouts run (:class:`TrackingSweepStage` only)."""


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
    libraries = (
        "numpy", "torch", "safetensors", "mcap", "protobuf", "matplotlib",
        "mujoco", "mjlab", "mujoco-warp", "warp-lang", "rsl-rl-lib",
    )  # fmt: skip
    description = "retarget-corruption ablation of the encoder (deploy / train regime)"
    unit_scoped_params = (
        "robot", "regime", "bias", "noise_rad", "shift_frames", "clip_offset_frames", "bias_rms_rad", "tracking_device",
    )  # fmt: skip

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
        tracker = self.tracker_unit(ctx)
        specs = []
        for point in grid_points(p):
            fingerprint = {"robot": robot, "regime": p.regime, "kind": point.kind, "magnitude": point.magnitude}
            if point.kind == "bias":
                fingerprint["bias_rms_rad"] = p.bias_rms_rad
            reads = {"ingest": None, "align": align, "label": None, "encoder": (ENCODER_VARIANT,)}
            labels = {"robot": robot, "regime": p.regime, "corruption": point.name}
            specs.append(UnitSpec(point.name, reads=reads, fingerprint=fingerprint, labels=labels))
            if tracker is not None:
                specs.append(
                    UnitSpec(
                        point.name + TRACKING_SUFFIX,
                        reads={**reads, "retarget": self._retarget_units(ctx, robot), "tracker": (tracker,)},
                        fingerprint={**fingerprint, "tracker": tracker, "device": p.tracking_device},
                        labels={**labels, "tracker": tracker},
                    )
                )
        return specs

    def tracker_unit(self, ctx: StageContext) -> str | None:
        """The tracker the tracking columns use: none here (this stage does not read the tracker stage)."""
        return None

    def tracking_note(self, ctx: StageContext) -> str:
        """What the tracking columns hold, for the report."""
        return (
            "no tracker: the workspace has no up-to-date tracker stage for this configuration "
            "(`pipeline run --until tracker` trains one; the sweep then fills these columns)"
        )

    def _retarget_units(self, ctx: StageContext, robot: str) -> tuple[str, ...]:
        return tuple(unit_name(c, robot) for c in read_split(ctx.input("ingest").file("catalog.json"))[1])

    def run_unit(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping[str, object]:
        if "tracker" in unit.labels:
            return self._run_tracking(ctx, unit, out_dir)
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
        from crossbfm.sweeps.report import (
            CLIP_COLUMNS,
            TRACKING_COLUMNS,
            clip_rows,
            sweep_rows,
            write_plot,
            write_table_csv,
            write_table_markdown,
        )

        points = [dict(r.metrics) for n, r in units.items() if not n.endswith(TRACKING_SUFFIX)]
        tracking = {
            n.removesuffix(TRACKING_SUFFIX): dict(r.metrics) for n, r in units.items() if n.endswith(TRACKING_SUFFIX)
        }
        rows = sweep_rows(points, tracking)
        write_table_csv(rows, out_dir / "corruption.csv")
        write_table_csv(clip_rows(points), out_dir / "corruption_clips.csv", CLIP_COLUMNS)
        note = self.tracking_note(ctx)
        write_table_markdown(rows, out_dir / "corruption.md", note)
        write_plot(rows, out_dir / "corruption.png")
        clean = rows[0]
        shown = ("alignment", "phase_cosine", "clips_recovered", "phase_offset_global_frames", "phase_cosine_global")
        shown += ("gap_remaining",) + (TRACKING_COLUMNS[:2] if tracking else ())
        return {
            "robot": clean["robot"],
            "regime": clean["regime"],
            "alignment_clean": clean["alignment"],
            "alignment_random": clean["alignment_random"],
            "tracking": note,
            "points": {r["corruption"]: {k: r[k] for k in shown} for r in rows},
        }

    def _run_tracking(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping[str, object]:
        """The tracking unit of a grid point: the tracker fed the encoder on the corrupted validation clips."""
        import json
        import os

        # the tracker stage's kernel cache (warp compiles once per robot geometry)
        os.environ.setdefault("WARP_CACHE_PATH", str(ctx.workspace / "cache" / "warp"))
        from crossbfm.datasets.reference_motion import resample_latent
        from crossbfm.determinism import DeterministicTorch
        from crossbfm.encoder.checkpoint import load_encoder
        from crossbfm.encoder.streaming import encode_sequence
        from crossbfm.robots import compile_robot
        from crossbfm.stages.encoder import encoder_configs, load_corpus
        from crossbfm.stages.tracker import build_references, resolve_device
        from crossbfm.sweeps.evaluate import corrupt_corpus
        from crossbfm.sweeps.tracking import latent_feeds, track_feeds
        from crossbfm.tracker.corpus import write_corpus
        from crossbfm.tracker.task import CONTROL_RATE_HZ

        p: SweepParams = ctx.params
        spec = unit.fingerprint
        corruption, robot_name, tracker = Corruption(spec["kind"], spec["magnitude"]), spec["robot"], spec["tracker"]
        corpus, fps_hz = load_corpus(ctx, (robot_name,))
        clips = corpus.validation_clips
        corrupted = corrupt_corpus(
            corpus, robot_name, corruption, seed=p.seed, fps_hz=fps_hz, bias_rms_rad=p.bias_rms_rad
        )
        trained_with = encoder_params(ctx)
        context_frames = encoder_configs(trained_with)[1].context_frames
        model = load_encoder(ctx.input("encoder").unit_dir(ENCODER_VARIANT) / "encoder.safetensors")
        with DeterministicTorch(trained_with.threads):
            inferred = [
                resample_latent(
                    encode_sequence(model, corrupted.features[robot_name][c], context_frames=context_frames),
                    fps_hz,
                    CONTROL_RATE_HZ,
                    f"clip {c!r} robot {robot_name!r} {corruption.name}",
                )
                for c in clips
            ]
        robot = compile_robot(robot_name)
        references = build_references(ctx, robot, clips)  # the clean motion, with z* as its latent
        feeds = latent_feeds(
            inferred, [r.latent for r in references], baselines=corruption.kind == "clean", seed=p.seed
        )
        ctx.scratch_dir.mkdir(parents=True, exist_ok=True)
        corpus_file = ctx.scratch_dir / "reference.npz"
        write_corpus(corpus_file, references)
        tracker_dir = ctx.input("tracker").unit_dir(tracker)
        results = track_feeds(
            robot, tracker_dir / "policy.pt", corpus_file, feeds, device=resolve_device(p.tracking_device)
        )
        budget = json.loads((tracker_dir / "metrics.json").read_text())["budget"]
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / TRACKING_FILE).write_text(json.dumps(results, sort_keys=True, indent=1) + "\n")
        return {
            **spec,
            "corruption": corruption.name,
            "clips": list(clips),
            "budget": budget,
            "feeds": {feed: result["summary"] for feed, result in results.items()},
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


class TrackingSweepStage(SweepStage):
    """The sweep with its closed-loop tracking columns: also reads the retarget and tracker stages."""

    inputs = SweepStage.inputs + ("retarget", "tracker")
    description = "retarget-corruption ablation of the encoder, with closed-loop tracking (deploy regime)"

    def tracker_unit(self, ctx: StageContext) -> str | None:
        """The robot's latent-conditioned tracker (lowest seed); ``None`` in the training regime or without one."""
        if ctx.params.regime != "deploy":
            return None
        robot = self._robot(ctx)
        trackers = [n for n in ctx.input("tracker").unit_names if n.split("__")[:2] == [robot, "latent"]]
        return min(trackers, key=lambda n: int(n.rsplit("seed", 1)[1]), default=None)

    def tracking_note(self, ctx: StageContext) -> str:
        robot, tracker = self._robot(ctx), self.tracker_unit(ctx)
        if ctx.params.regime != "deploy":
            return "not measured in the training regime (the trackers were trained against the deployed encoder)"
        if tracker is None:
            return f"no tracker: the tracker stage has no latent-conditioned tracker for robot {robot!r}"
        from crossbfm.sweeps.report import describe_budget

        budget = ctx.input("tracker").unit(tracker)["metrics"]["budget"]
        return (
            f"tracker `{tracker}` ({describe_budget(budget)}), closed loop on the validation clips with "
            "randomisation and noise off, fed the encoder's latents on the corrupted input and scored against "
            "the clean reference; tracking_gap_closed = (random - inferred) / (random - oracle) of joint MAEs, "
            "oracle = z*, random = one direction on the radius-16 sphere held per clip."
        )


def encoder_params(ctx: StageContext):
    """The encoder stage's parameters, rebuilt from its manifest (lists back to tuples)."""
    from crossbfm.stages.encoder import EncoderParams

    values = {k: tuple(v) if isinstance(v, list) else v for k, v in ctx.input("encoder").params.items()}
    return EncoderParams(**values)
