"""Label stage: the source BFM's latent of every frame of every clip, from the clip's G1 motion.

Shared unit ``source`` (built first, its key enters every clip's key):

* ``fb-offline`` (default): trains the forward-backward model of :mod:`crossbfm.bfm.fb_offline` on
  the G1 motion of the training clips (50 Hz transitions) and saves it in BFM-Zero's checkpoint
  layout, plus ``forward.safetensors`` and ``training.json`` (losses, F.B future-ranking AUC).
* ``bfm-zero``: validates the checkpoint at ``checkpoint`` and stores its backward map and
  normaliser in the same layout (its sha256 is part of the key).

Then one unit per clip: ``labels.mcap`` with ``z*_t = proj(B(o_t^G1))`` for every frame of the
clip's timeline (the retargeted G1 motion is on the human clip's frames), read back with
:func:`crossbfm.bfm.labels_io.read_latent_labels`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from crossbfm.bfm.configs import FBTrainingConfig, G1ObservationConfig
from crossbfm.bfm.g1_model import SOURCE_ROBOT
from crossbfm.pipeline.stage import Params, Stage, StageContext, UnitRecord, UnitSpec, unit_name

SOURCE_UNIT = "source"
LABELS_FILE = "labels.mcap"
TRAINING_FILE = "training.json"
FORWARD_FILE = "forward.safetensors"
CATALOG_FILE = "catalog.json"
MOTION_FILE = "motion.mcap"


_FB = FBTrainingConfig()
_OBS = G1ObservationConfig()


@dataclass(frozen=True, kw_only=True)
class LabelParams(Params):
    """Defaults of the ``fb_*`` fields and of the observation are those of the library configs."""

    source: Literal["fb-offline", "bfm-zero"] = "fb-offline"
    checkpoint: str | None = None  # BFM-Zero release folder or model.safetensors (source "bfm-zero")
    root_angular_velocity_frame: Literal["world", "body"] = _OBS.root_angular_velocity_frame
    fb_train_split: Literal["train", "all"] = "train"
    fb_steps: int = _FB.steps
    fb_batch_size: int = _FB.batch_size
    fb_learning_rate: float = _FB.learning_rate
    fb_discount: float = _FB.discount
    fb_target_tau: float = _FB.target_tau
    fb_orthonormality_coef: float = _FB.orthonormality_coef
    fb_forward_hidden_dim: int = _FB.forward_hidden_dim
    fb_ranking_horizon_steps: int = 25  # F.B ranking metric: true futures within 0.5 s
    threads: int = _FB.threads
    seed: int = _FB.seed


class LabelStage(Stage):
    name = "label"
    Params = LabelParams
    inputs = ("ingest", "retarget")
    libraries = ("numpy", "torch", "mujoco", "safetensors", "mcap", "protobuf")
    description = "source BFM latents (G1 backward map, fb-offline or bfm-zero) per frame"

    # ----------------------------------------------------------------- planning
    def validate(self, ctx: StageContext) -> None:
        from crossbfm.errors import ConfigError, InputError

        params: LabelParams = ctx.params
        if params.fb_steps < 1 or params.fb_batch_size < 2 or params.threads < 1:
            raise ConfigError(
                f"label.fb_steps >= 1, label.fb_batch_size >= 2 and label.threads >= 1 needed; got "
                f"{params.fb_steps}, {params.fb_batch_size}, {params.threads}"
            )
        if params.source == "bfm-zero":
            if params.checkpoint is None:
                raise ConfigError("label.source = 'bfm-zero' needs label.checkpoint (a BFM-Zero release folder)")
            from crossbfm.bfm.checkpoint import resolve_checkpoint_file

            resolve_checkpoint_file(Path(params.checkpoint).expanduser())
        missing = [
            clip for clip in _clips(ctx) if unit_name(clip, SOURCE_ROBOT) not in ctx.input("retarget").unit_names
        ]
        if missing:
            raise InputError(f"label needs every clip retargeted onto robot {SOURCE_ROBOT!r}; missing clips: {missing}")
        if params.source == "fb-offline" and not _training_clips(ctx):
            raise InputError(f"label: no {params.fb_train_split!r} clips to train the fb-offline source on")

    def shared_unit(self, ctx: StageContext) -> UnitSpec:
        from crossbfm.bfm.g1_model import g1_fingerprint

        params: LabelParams = ctx.params
        fingerprint = {"g1": g1_fingerprint()}
        if params.source == "bfm-zero":
            import hashlib

            from crossbfm.bfm.checkpoint import resolve_checkpoint_file

            file = resolve_checkpoint_file(Path(params.checkpoint).expanduser())
            fingerprint["checkpoint_sha256"] = hashlib.sha256(file.read_bytes()).hexdigest()
            return UnitSpec(SOURCE_UNIT, reads={}, fingerprint=fingerprint, labels={"source": params.source})
        reads = {"retarget": tuple(unit_name(clip, SOURCE_ROBOT) for clip in _training_clips(ctx))}
        return UnitSpec(SOURCE_UNIT, reads=reads, fingerprint=fingerprint, labels={"source": params.source})

    def units(self, ctx: StageContext) -> Sequence[UnitSpec]:
        from crossbfm.bfm.g1_model import g1_fingerprint

        fingerprint = {"g1": g1_fingerprint()}
        return [
            UnitSpec(
                clip,
                reads={"retarget": (unit_name(clip, SOURCE_ROBOT),)},
                fingerprint=fingerprint,
                labels={"clip": clip, "robot": SOURCE_ROBOT},
            )
            for clip in _clips(ctx)
        ]

    # ----------------------------------------------------------------- work
    def run_unit(self, ctx: StageContext, unit: UnitSpec, out_dir: Path) -> Mapping:
        if unit.name == SOURCE_UNIT:
            return _build_source(ctx, out_dir)
        return _label_clip(ctx, unit.name, out_dir)

    def finalize(self, ctx: StageContext, units: Mapping[str, UnitRecord], out_dir: Path) -> Mapping:
        params: LabelParams = ctx.params
        clip_units = [u for name, u in units.items() if name != SOURCE_UNIT]
        summary = {
            "source": params.source,
            "clips": len(clip_units),
            "frames": int(sum(u.metrics.get("frames", 0) for u in clip_units)),
        }
        if ctx.shared_dir is not None and (ctx.shared_dir / TRAINING_FILE).is_file():
            summary["training"] = json.loads((ctx.shared_dir / TRAINING_FILE).read_text())
        (out_dir / "summary.json").write_text(json.dumps(summary, sort_keys=True, indent=1) + "\n")
        return summary


def _obs_config(params: LabelParams) -> G1ObservationConfig:
    return G1ObservationConfig(root_angular_velocity_frame=params.root_angular_velocity_frame)


def _catalog(ctx: StageContext):
    from crossbfm.datasets.catalog import read_catalog

    return read_catalog(ctx.input("ingest").file(CATALOG_FILE))


def _clips(ctx: StageContext) -> list[str]:
    """Clips in catalog order."""
    return list(_catalog(ctx))


def _training_clips(ctx: StageContext) -> list[str]:
    params: LabelParams = ctx.params
    return [clip for clip, entry in _catalog(ctx).items() if params.fb_train_split == "all" or entry.split == "train"]


def _read_g1_motion(ctx: StageContext, clip: str):
    """The clip's retargeted G1 motion (:class:`crossbfm.datasets.robot_motion.RobotMotion`)."""
    from crossbfm.bfm.g1_obs import G1_JOINT_NAMES
    from crossbfm.datasets.robot_motion import read_robot_motion
    from crossbfm.errors import InputError

    path = ctx.input("retarget").unit_dir(unit_name(clip, SOURCE_ROBOT)) / MOTION_FILE
    motion = read_robot_motion(path)
    if tuple(motion.joint_names) != G1_JOINT_NAMES:
        raise InputError(
            f"{path}: clip {clip!r} robot {SOURCE_ROBOT}: joints {motion.joint_names} are not G1's {G1_JOINT_NAMES}"
        )
    return motion


def _build_source(ctx: StageContext, out_dir: Path) -> Mapping:
    from crossbfm.bfm.checkpoint import load_backward_model, save_backward_model

    params: LabelParams = ctx.params
    if params.source == "bfm-zero":
        model, file = load_backward_model(Path(params.checkpoint).expanduser())
        save_backward_model(model, out_dir, {"source": "bfm-zero", "z_dim": model.z_dim})
        return {"source": "bfm-zero", "z_dim": model.z_dim}

    from safetensors.torch import save_file

    from crossbfm.bfm.fb_offline import TransitionCorpus, future_ranking_auc, train_fb
    from crossbfm.bfm.g1_obs import G1ObservationBuilder

    config = FBTrainingConfig(
        steps=params.fb_steps,
        batch_size=params.fb_batch_size,
        learning_rate=params.fb_learning_rate,
        discount=params.fb_discount,
        target_tau=params.fb_target_tau,
        orthonormality_coef=params.fb_orthonormality_coef,
        forward_hidden_dim=params.fb_forward_hidden_dim,
        seed=params.seed,
        threads=params.threads,
    )
    builder = G1ObservationBuilder(_obs_config(params))
    clips = _training_clips(ctx)
    motions = [_read_g1_motion(ctx, clip) for clip in clips]
    corpus = TransitionCorpus.from_motions(
        builder, [(c, m.qpos, m.qvel, m.fps) for c, m in zip(clips, motions, strict=True)]
    )
    model, metrics = train_fb(corpus, config, show_progress=True)
    metrics["future_ranking_auc"] = future_ranking_auc(
        model, corpus, params.fb_ranking_horizon_steps, num_pairs=4096, seed=params.seed
    )
    metrics["clips"] = clips
    save_backward_model(model.backward, out_dir, {"source": "fb-offline", **dataclasses.asdict(config)})
    save_file({k: v.contiguous() for k, v in model.forward.state_dict().items()}, str(out_dir / FORWARD_FILE))
    (out_dir / TRAINING_FILE).write_text(json.dumps(metrics, sort_keys=True, indent=1) + "\n")
    return {k: v for k, v in metrics.items() if k != "clips"}


def _label_clip(ctx: StageContext, clip: str, out_dir: Path) -> Mapping:
    import numpy as np

    from crossbfm.bfm.checkpoint import WEIGHTS_FILE
    from crossbfm.bfm.labels_io import write_latent_labels
    from crossbfm.bfm.sources import load_source
    from crossbfm.errors import InputError

    params: LabelParams = ctx.params
    motion = _read_g1_motion(ctx, clip)
    source = load_source(params.source, ctx.shared_dir / WEIGHTS_FILE, _obs_config(params), threads=params.threads)
    try:
        latents = source.motion_latents(motion.qpos, motion.qvel)  # (T, d), one per frame of the clip
    except InputError as exc:
        raise InputError(f"clip {clip!r} robot {SOURCE_ROBOT}: {exc}") from None
    write_latent_labels(
        out_dir / LABELS_FILE,
        latents,
        motion.fps,
        {
            "clip": clip,
            "robot": SOURCE_ROBOT,
            "source": params.source,
            "root_angular_velocity_frame": params.root_angular_velocity_frame,
        },
        start_frame=motion.start_frame,
    )
    step_cos = np.sum(latents[1:] * latents[:-1], axis=1) / source.z_dim if len(latents) > 1 else np.ones(1)
    return {"frames": int(len(latents)), "z_dim": source.z_dim, "mean_cos_next_frame": float(step_cos.mean())}
