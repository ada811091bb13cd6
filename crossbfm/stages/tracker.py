"""Tracker stage: latent- and joint-conditioned PPO trackers per robot, in mjlab (CPU or GPU).

One unit per robot x conditioning (``latent``, ``joint``) x seed. A unit builds the robot's
reference corpus from the toolkit's own artifacts (each training clip's ``motion.mcap`` resampled
to the 50 Hz control rate with MuJoCo FK bodies, the release NPZ's code path, plus the latent
field: the G1 labels z* for ``latent_source="oracle"``, or the robot's own causal encoder output
on its canonical frames for ``"encoder"``), then trains the tracker (:mod:`crossbfm.tracker.train`)
and writes ``reference.npz``, ``policy.pt``, ``policy.onnx``, ``curves.mcap`` and
``metrics.json``. A killed unit resumes from the last checkpoint in its scratch folder.

Budgets: ``preset="smoke"`` (32 envs x 4 iterations: a CPU smoke run that shows the loop works,
not a trained tracker); ``preset="paper"`` (4096 envs x 30,000 iterations, a GPU's job);
``num_envs`` / ``iterations`` override either.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import Params, Stage, StageContext, UnitRecord, UnitResources, UnitSpec, unit_name

PRESETS: dict[str, tuple[int, int]] = {"smoke": (32, 4), "paper": (4096, 30_000)}
"""``preset -> (num_envs, iterations)``."""
REFERENCE_FILE = "reference.npz"
METRICS_FILE = "metrics.json"
ENCODER_VARIANT = "unified"


@dataclass(frozen=True, kw_only=True)
class TrackerParams(Params):
    robots: tuple[str, ...] = ()
    """Robots to train trackers for (empty: every robot of the align stage)."""
    conditioning: tuple[str, ...] = ("latent", "joint")
    latent_source: Literal["oracle", "encoder"] = "oracle"
    preset: Literal["smoke", "paper"] = "smoke"
    num_envs: int | None = None
    iterations: int | None = None
    seeds: tuple[int, ...] = (0,)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    checkpoint_every: int = 50
    threads: int = 1
    """torch CPU threads; mjlab on CPU is fastest with one (OMP_NUM_THREADS=1)."""
    randomise: bool = True
    """Domain randomisation and actor noise during training."""


class TrackerStage(Stage):
    name = "tracker"
    Params = TrackerParams
    inputs = ("ingest", "retarget", "align", "label", "encoder")
    libraries = ("numpy", "torch", "mujoco", "mjlab", "mujoco-warp", "warp-lang", "rsl-rl-lib")
    description = "latent- and joint-conditioned PPO trackers per robot (mjlab, rsl-rl)"
    unit_scoped_params = ("robots", "conditioning", "seeds")

    def resources(self, params: TrackerParams) -> UnitResources:
        return UnitResources.training(params.threads, 1, params.device)

    def validate(self, ctx: StageContext) -> None:
        from crossbfm.tracker.task import CONDITIONINGS

        p: TrackerParams = ctx.params
        bad = sorted(set(p.conditioning) - set(CONDITIONINGS))
        if bad or not p.conditioning:
            raise ConfigError(f"tracker.conditioning {list(p.conditioning)}: choose from {list(CONDITIONINGS)}")
        if not p.seeds:
            raise ConfigError("tracker.seeds is empty; give at least one seed")
        num_envs, iterations = budget(p)
        if num_envs < 1 or iterations < 1 or p.checkpoint_every < 1 or p.threads < 1:
            raise ConfigError(
                f"tracker: num_envs ({num_envs}), iterations ({iterations}), checkpoint_every and threads must be >= 1"
            )
        _robots(ctx)
        if not _train_clips(ctx):
            raise InputError("tracker: the ingest catalog has no train clips to build references from")
        try:
            import mjlab  # noqa: F401
        except ImportError as error:
            raise ConfigError(f"the tracker stage needs mjlab ({error}); install with scripts/install.sh") from None

    def units(self, ctx: StageContext) -> Sequence[UnitSpec]:
        from crossbfm.stages.retarget import recorded_robot

        p: TrackerParams = ctx.params
        clips = _train_clips(ctx)
        specs = []
        for robot in _robots(ctx):
            config = recorded_robot(ctx.input("retarget"), robot)
            reads = {
                "ingest": None,
                "retarget": tuple(unit_name(c, robot) for c in clips),
                "label": tuple(clips),
            }
            if p.latent_source == "encoder":
                reads["align"] = tuple(unit_name(c, robot) for c in clips)
                reads["encoder"] = (ENCODER_VARIANT,)
            for conditioning in p.conditioning:
                for seed in p.seeds:
                    specs.append(
                        UnitSpec(
                            unit_name(robot, conditioning, f"seed{seed}"),
                            reads=reads,
                            fingerprint={"robot": config.fingerprint(), "conditioning": conditioning, "seed": seed},
                            labels={"robot": robot, "conditioning": conditioning, "seed": str(seed)},
                        )
                    )
        return specs

    def run_unit(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping:
        import os

        # the kernel cache lives in the workspace, so warp compiles its kernels once (~1 min on CPU)
        os.environ.setdefault("WARP_CACHE_PATH", str(ctx.workspace / "cache" / "warp"))
        import torch

        from crossbfm.robots import compile_robot
        from crossbfm.stages.retarget import recorded_robot
        from crossbfm.tracker.corpus import write_corpus
        from crossbfm.tracker.task import TaskConfig
        from crossbfm.tracker.train import TrainSettings, train_tracker

        p: TrackerParams = ctx.params
        robot_name, conditioning, seed = unit.labels["robot"], unit.labels["conditioning"], int(unit.labels["seed"])
        robot = compile_robot(recorded_robot(ctx.input("retarget"), robot_name))
        out_dir.mkdir(parents=True, exist_ok=True)
        corpus = write_corpus(
            out_dir / REFERENCE_FILE, build_references(ctx, robot, _train_clips(ctx), p.latent_source)
        )
        num_envs, iterations = budget(p)
        settings = TrainSettings(
            num_envs=num_envs,
            iterations=iterations,
            seed=seed,
            device=resolve_device(p.device),
            checkpoint_every=p.checkpoint_every,
        )
        threads = torch.get_num_threads()
        torch.set_num_threads(p.threads)
        try:
            metrics = train_tracker(
                robot,
                conditioning,
                out_dir / REFERENCE_FILE,
                settings,
                TaskConfig(randomise=p.randomise),
                scratch_dir=ctx.scratch_dir,
                out_dir=out_dir,
            )
        finally:
            torch.set_num_threads(threads)
        metrics = {**metrics, "seed": seed, "latent_source": p.latent_source, "reference": corpus, "preset": p.preset}
        (out_dir / METRICS_FILE).write_text(json.dumps(metrics, sort_keys=True, indent=1, allow_nan=False) + "\n")
        return _summary(metrics)

    def finalize(self, ctx: StageContext, units: Mapping[str, UnitRecord], out_dir: Path) -> Mapping:
        rows = {name: dict(record.metrics) for name, record in units.items()}
        (out_dir / "trackers.json").write_text(json.dumps(rows, sort_keys=True, indent=1) + "\n")
        header = "| tracker | budget (envs x iterations = env steps, device) | episode length [s] | tracking reward (mean of terms, 1 = exact) | env-steps/s |"
        lines = [header, "|---|---|---|---|---|"]
        for name, m in rows.items():
            b = m["budget"]
            lines.append(
                f"| {name} | {b['num_envs']} x {b['iterations']} = {b['env_steps']:,}, {b['device']} | "
                f"{m['episode_length_s']:.2f} | {m['tracking_reward']:.3f} | {m['env_steps_per_s']:.0f} |"
            )
        (out_dir / "trackers.md").write_text("\n".join(lines) + "\n")
        return {"trackers": len(rows), "env_steps": sum(m["budget"]["env_steps"] for m in rows.values())}


def budget(p: TrackerParams) -> tuple[int, int]:
    """``(num_envs, iterations)``: the preset's, with explicit values taking precedence."""
    num_envs, iterations = PRESETS[p.preset]
    return (p.num_envs or num_envs, p.iterations or iterations)


def resolve_device(device: str) -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("tracker.device = 'cuda' but torch sees no CUDA device; use 'auto' or 'cpu'")
    return device


def _summary(metrics: Mapping) -> dict:
    from crossbfm.tracker.task import TRACKING_TERMS

    terms = metrics["final_reward_terms"]
    length = metrics["final"].get("episode_length_s")
    return {
        "budget": metrics["budget"],
        "episode_length_s": length if length == length else None,  # NaN: no episode ended
        "tracking_reward": sum(terms[t] for t in TRACKING_TERMS) / len(TRACKING_TERMS),
        "reward_terms": terms,
        "env_steps_per_s": metrics["mean_env_steps_per_s"],
    }


def _robots(ctx: StageContext) -> list[str]:
    p: TrackerParams = ctx.params
    available = sorted({name.rsplit("__", 1)[1] for name in ctx.input("retarget").unit_names})
    unknown = sorted(set(p.robots) - set(available))
    if unknown:
        raise ConfigError(f"tracker.robots {unknown} were not retargeted; robots there: {available}")
    return list(p.robots) or available


def _train_clips(ctx: StageContext) -> tuple[str, ...]:
    from crossbfm.stages.encoder import read_split

    train, _, _ = read_split(ctx.input("ingest").file("catalog.json"))
    return train


def build_references(ctx: StageContext, robot, clips: Sequence[str], latent_source: str = "oracle") -> list:
    """The reference motion of every clip for ``robot`` at the control rate, with its latent field:
    the G1 labels (``"oracle"``) or the robot's encoder output (``"encoder"``)."""
    from crossbfm.bfm.labels_io import read_latent_labels
    from crossbfm.datasets.reference_motion import resample_motion
    from crossbfm.datasets.robot_motion import read_robot_motion
    from crossbfm.stages.label import LABELS_FILE
    from crossbfm.stages.retarget import MOTION_FILE
    from crossbfm.tracker.task import CONTROL_RATE_HZ

    encoder = unified_encoder(ctx) if latent_source == "encoder" else None
    references = []
    for clip in clips:
        motion_path = ctx.input("retarget").unit_dir(unit_name(clip, robot.name)) / MOTION_FILE
        motion = read_robot_motion(motion_path)
        if encoder is None:
            latent = read_latent_labels(ctx.input("label").unit_dir(clip) / LABELS_FILE)
        else:
            latent = encode_clip(ctx, encoder, clip, robot.name)
        references.append(resample_motion(robot, motion, latent, rate_hz=CONTROL_RATE_HZ, where=str(motion_path)))
    return references


def unified_encoder(ctx: StageContext):
    """The encoder stage's unified variant and its inference context (frames)."""
    return variant_encoder(ctx, ENCODER_VARIANT)


def variant_encoder(ctx: StageContext, variant: str):
    """The encoder stage's ``variant`` (``unified``, ``loro__h1``, ...) and its inference context (frames)."""
    from crossbfm.encoder.checkpoint import load_encoder

    entry = ctx.input("encoder")
    try:
        path = entry.unit_dir(variant) / "encoder.safetensors"
    except KeyError:
        raise InputError(
            f"the encoder stage has no {variant!r} variant (variants there: {entry.unit_names}); "
            "the unified one is on by default (encoder.unified = true)"
        ) from None
    return load_encoder(path), int(entry.params["context_frames"])


def encode_clip(ctx: StageContext, encoder, clip: str, robot: str):
    """The robot's causal encoder output ẑ over the clip (as a stream would give it)."""
    from crossbfm.datasets.canonical import read_canonical
    from crossbfm.encoder.streaming import encode_sequence
    from crossbfm.stages.align import CANONICAL_FILE

    model, context_frames = encoder
    features = read_canonical(ctx.input("align").unit_dir(unit_name(clip, robot)) / CANONICAL_FILE)
    return encode_sequence(model, features, context_frames=context_frames)
