"""Flow stage: the latent generator, a conditional rectified-flow model over the shared latent space.

Inputs: the ingest split (``catalog.json``; clip names give the modes), the per-clip G1 latents
(label units: the robot-independent targets the encoder is distilled onto) and one robot's
canonical frames as the per-frame motion condition (align units ``clip__<motion_robot>``). One
unit, ``generator``, writes ``flow.safetensors``, ``curves.mcap`` and ``metrics.json``
(:mod:`crossbfm.flow.run`); an interrupted unit resumes from its per-epoch checkpoint in the
engine's scratch folder. ``pipeline generate`` samples latent streams from it.

Budgets: ``preset="embedded"`` (width 256, 2 layers, 4 heads; 6 epochs x 40 steps of 16 chunks:
a few CPU minutes) and ``preset="paper"`` (the paper's model: width 512, 6 layers, 8 heads; 100
epochs x 1,000 steps of 256 chunks, a GPU's job with ``device="auto"``); ``width``, ``layers``,
``heads``, ``epochs``, ``steps_per_epoch`` and ``batch_chunks`` override either.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import Params, Stage, StageContext, UnitRecord, UnitResources, UnitSpec, unit_name
from crossbfm.stages.encoder import check_processes

if TYPE_CHECKING:
    from crossbfm.flow.dataset import FlowCorpus
    from crossbfm.flow.model import FlowConfig
    from crossbfm.flow.train import FlowTrainConfig

UNIT = "generator"


@dataclass(frozen=True)
class FlowBudget:
    width: int
    layers: int
    heads: int
    epochs: int
    steps_per_epoch: int
    batch_chunks: int


PRESETS: dict[str, FlowBudget] = {
    "embedded": FlowBudget(width=256, layers=2, heads=4, epochs=6, steps_per_epoch=40, batch_chunks=16),
    "paper": FlowBudget(width=512, layers=6, heads=8, epochs=100, steps_per_epoch=1000, batch_chunks=256),
}


@dataclass(frozen=True, kw_only=True)
class FlowParams(Params):
    preset: Literal["embedded", "paper"] = "embedded"
    width: int | None = None
    layers: int | None = None
    heads: int | None = None
    epochs: int | None = None
    steps_per_epoch: int | None = None
    batch_chunks: int | None = None
    ff_multiplier: int = 2
    chunk_frames: int = 64
    history_frames: int = 16
    learning_rate: float = 3e-4
    weight_decay: float = 1e-4
    grad_clip_norm: float = 1.0
    condition_dropout: float = 0.1
    motion_robot: str = "g1"
    """Robot whose canonical frames are the motion condition."""
    sample_steps: int = 20
    guidance: float = 2.5
    eval_frames: int = 192
    """Frames of each generated stream in the held-out evaluation (3 chunks)."""
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: int = 2
    """CPU threads for training and sampling; results are byte-identical for equal values."""
    processes: int = 1
    """Data-parallel training processes (torchrun; gloo on CPU, NCCL with one GPU each).
    ``batch_chunks`` is per process: N processes follow one with ``N x batch_chunks``."""


def budget(p: FlowParams) -> FlowBudget:
    """The preset's budget, with explicit values taking precedence."""
    base = PRESETS[p.preset]
    return FlowBudget(
        **{
            name: getattr(p, name) if getattr(p, name) is not None else getattr(base, name)
            for name in FlowBudget.__dataclass_fields__
        }
    )


def flow_configs(p: FlowParams, modes: Sequence[str]) -> tuple[FlowConfig, FlowTrainConfig]:
    """The model and training configurations the parameters describe, for ``modes``."""
    from crossbfm.flow.model import FlowConfig
    from crossbfm.flow.train import FlowTrainConfig

    b = budget(p)
    if p.history_frames > p.chunk_frames:
        raise ConfigError(f"flow history_frames={p.history_frames} must be <= chunk_frames={p.chunk_frames}")
    if p.eval_frames <= 0 or p.sample_steps <= 0:
        raise ConfigError(f"flow eval_frames={p.eval_frames} and sample_steps={p.sample_steps} must be positive")
    model = FlowConfig(
        modes=tuple(modes),
        width=b.width,
        layers=b.layers,
        heads=b.heads,
        ff_multiplier=p.ff_multiplier,
        chunk_frames=p.chunk_frames,
        history_frames=p.history_frames,
    )
    train = FlowTrainConfig(
        epochs=b.epochs,
        steps_per_epoch=b.steps_per_epoch,
        batch_chunks=b.batch_chunks,
        learning_rate=p.learning_rate,
        weight_decay=p.weight_decay,
        grad_clip_norm=p.grad_clip_norm,
        condition_dropout=p.condition_dropout,
        seed=p.seed,
        device=p.device,
    )
    return model, train


class FlowStage(Stage):
    name = "flow"
    Params = FlowParams
    inputs = ("ingest", "align", "label")
    libraries = ("numpy", "torch", "safetensors", "mcap", "protobuf")
    description = "latent generator: conditional rectified flow over latent chunks (mode, history, motion)"

    def resources(self, params: FlowParams) -> UnitResources:
        return UnitResources.training(params.threads, params.processes, params.device)

    def processes(self, params: FlowParams) -> int:
        return params.processes

    def validate(self, ctx: StageContext) -> None:
        flow_configs(ctx.params, ())
        self._motion_units(ctx)
        check_processes(ctx.params.processes, self.name)

    def units(self, ctx: StageContext) -> Sequence[UnitSpec]:
        return [
            UnitSpec(
                UNIT,
                reads={"ingest": None, "align": self._motion_units(ctx), "label": None},
                labels={"unit": UNIT, "robot": ctx.params.motion_robot},
            )
        ]

    def run_unit(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping[str, object]:
        from crossbfm.determinism import DeterministicTorch
        from crossbfm.flow.run import run_flow

        p = ctx.params
        corpus = load_flow_corpus(ctx)
        model_config, train_config = flow_configs(p, corpus.modes)
        with DeterministicTorch(p.threads):
            return run_flow(
                corpus,
                model_config,
                train_config,
                scratch_dir=ctx.scratch_dir,
                out_dir=out_dir,
                eval_frames=p.eval_frames,
                sample_steps=p.sample_steps,
                guidance=p.guidance,
                progress=True,
            )

    def finalize(self, ctx: StageContext, units: Mapping[str, UnitRecord], out_dir: Path) -> Mapping[str, object]:
        m = units[UNIT].metrics
        evaluation = m.get("evaluation") or {}
        summary: dict[str, object] = {k: m[k] for k in ("parameters", "steps", "train_loss", "held_out_loss") if k in m}
        for name in ("real", "conditional", "unconditional", "shuffled"):
            for key, value in (evaluation.get(name) or {}).items():
                summary[f"{name}_{key}"] = value
        return summary

    def _motion_units(self, ctx: StageContext) -> tuple[str, ...]:
        robot = ctx.params.motion_robot
        units = ctx.input("align").unit_names
        available = sorted({n.rpartition("__")[2] for n in units})
        chosen = tuple(n for n in units if n.rpartition("__")[2] == robot)
        if not chosen:
            raise ConfigError(f"flow.motion_robot {robot!r} is not in the align stage; robots there: {available}")
        return chosen


def load_flow_corpus(ctx: StageContext) -> FlowCorpus:
    """Latents (label stage), motion features (align, ``motion_robot``) and split (ingest) of every clip."""
    from crossbfm.bfm.labels_io import read_latent_labels
    from crossbfm.datasets.canonical import read_canonical
    from crossbfm.flow.dataset import FlowCorpus
    from crossbfm.stages.align import CANONICAL_FILE
    from crossbfm.stages.encoder import read_split, upstream_file
    from crossbfm.stages.label import LABELS_FILE

    train, validation, _ = read_split(ctx.input("ingest").file("catalog.json"))
    robot = ctx.params.motion_robot
    label, align = ctx.input("label"), ctx.input("align")
    latents = {
        c: read_latent_labels(upstream_file(label, c, LABELS_FILE, f"clip {c!r} labels")) for c in train + validation
    }
    motion = {
        c: read_canonical(upstream_file(align, unit_name(c, robot), CANONICAL_FILE, f"clip {c!r} robot {robot!r}"))
        for c in train + validation
    }
    for clip in latents:
        if len(latents[clip]) != len(motion[clip]):
            raise InputError(
                f"clip {clip!r} robot {robot!r}: {len(motion[clip])} canonical frames but {len(latents[clip])} label frames"
            )
    return FlowCorpus(latents=latents, motion=motion, train_clips=train, validation_clips=validation)
