"""What the viewer shows, read from the store: one clip's human motion and every robot's motion.

:func:`load_view_clip` gathers, for one clip, the human skeleton (ingest), each robot's ``qpos``
(retarget), its joint-slot angles (align's canonical frames, when built) and the per-frame cosine
between the encoder's latent and the G1 label (when the label and encoder stages are built).
Every array is on the human clip's timeline (``T`` frames), except the trackers' closed-loop
rollouts (:class:`RolloutTrack`, from the evaluate stage's tracking units, on request), which
are at the control rate.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from crossbfm.datasets.human import HumanMotion
from crossbfm.errors import ConfigError, InputError
from crossbfm.pipeline.stage import StageEntry, unit_name
from crossbfm.robots.config import RobotConfig

ENCODER_VARIANT = "unified"


@dataclass(frozen=True)
class RobotTrack:
    """One robot on the clip's timeline.

    Attributes:
        config: The robot's config, as the retarget stage recorded it (a registry name or a path).
        qpos: ``(T, nq)`` generalised positions (free joint first).
        slot_pos_rad: ``(T, 33)`` canonical joint-slot angles, or ``None`` without the align stage.
        slot_present: ``(33,)`` bool, which slots the robot fills (``None`` with ``slot_pos_rad``).
        latent_cosine: ``(T,)`` cos(z_hat, z*) of the unified encoder, or ``None``.
    """

    robot: str
    config: RobotConfig
    qpos: np.ndarray
    slot_pos_rad: np.ndarray | None = None
    slot_present: np.ndarray | None = None
    latent_cosine: np.ndarray | None = None


@dataclass(frozen=True)
class RolloutTrack:
    """A tracker's closed-loop rollout of the clip (an evaluate tracking unit's ``rollout.npz``).

    Attributes:
        name: ``<robot>__<conditioning>__seed<k>__<feed>``, its entity under ``/world``.
        robot: The robot it drives (its reference is that robot's retargeted motion).
        rate_hz: Control rate of the reference it tracked.
        first_frame: The reference frame (at ``rate_hz``) ``qpos[0]`` was scored against; row
            ``k`` is at ``(first_frame + k) / rate_hz`` s on the clip's timeline.
        qpos: ``(K, nq)`` executed, to the clip's end or the fall.
        joint_error_rad: ``(K,)`` mean over joints of ``|q - q_ref|`` against the reference it tracked.
        fell: Whether the rollout ended in a fall.
    """

    name: str
    robot: str
    rate_hz: float
    first_frame: int
    qpos: np.ndarray
    joint_error_rad: np.ndarray
    fell: bool


@dataclass(frozen=True)
class ViewClip:
    clip: str
    human: HumanMotion
    robots: dict[str, RobotTrack]
    rollouts: dict[str, RolloutTrack] = field(default_factory=dict)

    @property
    def fps(self) -> float:
        return self.human.fps

    @property
    def num_frames(self) -> int:
        return self.human.num_frames


def read_robot_qpos(retarget: StageEntry, clip: str, robot: str) -> np.ndarray:
    """``(T, nq)`` qpos of a retargeted clip (the retarget stage's ``motion.mcap``)."""
    from crossbfm.datasets.robot_motion import read_robot_motion

    return np.asarray(read_robot_motion(retarget.unit_dir(unit_name(clip, robot)) / "motion.mcap").qpos)


def robots_of(retarget: StageEntry, clip: str) -> list[str]:
    """Robots the retarget stage produced for ``clip``, in unit order."""
    return [name.rsplit("__", 1)[1] for name in retarget.unit_names if name.rsplit("__", 1)[0] == clip]


def _slots(align: StageEntry, clip: str, robot: str) -> tuple[np.ndarray, np.ndarray]:
    from crossbfm.datasets.canonical import JOINT_MASK, JOINT_POS, read_canonical
    from crossbfm.stages.align import CANONICAL_FILE

    frames = read_canonical(align.unit_dir(unit_name(clip, robot)) / CANONICAL_FILE)
    return frames[:, JOINT_POS].astype(np.float64), frames[0, JOINT_MASK] > 0.5


def _latent_cosines(align: StageEntry, label: StageEntry, encoder: StageEntry, clip: str, robots: list[str]) -> dict[str, np.ndarray]:
    """``{robot: (T,)}`` per-frame cos(z_hat, z*) of the unified encoder (robots it was trained on)."""
    from crossbfm.bfm.labels_io import read_latent_labels
    from crossbfm.datasets.canonical import read_canonical
    from crossbfm.encoder import encode_sequence, load_encoder
    from crossbfm.stages.align import CANONICAL_FILE
    from crossbfm.stages.label import LABELS_FILE

    if ENCODER_VARIANT not in encoder.unit_names:
        return {}
    model = load_encoder(encoder.unit_dir(ENCODER_VARIANT) / "encoder.safetensors")
    context = int(encoder.params["context_frames"])
    z_star = read_latent_labels(label.unit_dir(clip) / LABELS_FILE).astype(np.float64)
    result = {}
    for robot in robots:
        features = read_canonical(align.unit_dir(unit_name(clip, robot)) / CANONICAL_FILE)
        z_hat = encode_sequence(model, features, context_frames=context).astype(np.float64)
        norms = np.linalg.norm(z_hat, axis=1) * np.linalg.norm(z_star, axis=1)
        result[robot] = np.einsum("td,td->t", z_hat, z_star) / np.maximum(norms, 1e-12)
    return result


def load_view_clip(
    pipeline, clip: str | None = None, robots: tuple[str, ...] = (), rollout_feed: str | None = None
) -> ViewClip:
    """One clip (default: the first ingested) and ``robots`` (default: all retargeted) from the store.

    ``pipeline`` is a :class:`crossbfm.pipeline.Pipeline`; the entries of its current
    configuration are read. ingest and retarget must be built; align, label and encoder add
    their panels when built. ``rollout_feed`` (``oracle``, ``encoder``, ``random_held`` or
    ``random_shuffled``) adds every evaluated tracker of the chosen robots: the latent-conditioned
    ones fed that latent, the joint-conditioned ones (the evaluate stage must be built).
    """
    from crossbfm.datasets.human_mcap import read_human_motion
    from crossbfm.stages.ingest import MOTION_FILE
    from crossbfm.stages.retarget import recorded_robot

    ingest, retarget = pipeline.entry("ingest"), pipeline.entry("retarget")
    if ingest is None or retarget is None:
        missing = [s for s, e in (("ingest", ingest), ("retarget", retarget)) if e is None]
        raise ConfigError(f"the viewer needs the {' and '.join(missing)} stage built: run `pipeline run --until retarget` first")
    clips = [name for name in ingest.unit_names if (ingest.unit_dir(name) / MOTION_FILE).is_file()]
    clip = clip or (clips[0] if clips else None)
    if clip not in clips:
        raise ConfigError(f"clip {clip!r} is not in the ingest stage; clips: {clips}")
    produced = robots_of(retarget, clip)
    unknown = sorted(set(robots) - set(produced))
    if unknown or not produced:
        raise ConfigError(f"robots {unknown} were not retargeted for clip {clip!r}; retargeted: {produced}")
    chosen = [r for r in produced if not robots or r in robots]
    human = read_human_motion(ingest.unit_dir(clip) / MOTION_FILE)
    align = _optional(pipeline, "align")
    label, encoder = _optional(pipeline, "label"), _optional(pipeline, "encoder")
    cosines = _latent_cosines(align, label, encoder, clip, chosen) if align and label and encoder else {}
    tracks = {}
    for robot in chosen:
        qpos = read_robot_qpos(retarget, clip, robot)
        if len(qpos) != human.num_frames:
            raise InputError(f"clip {clip!r} robot {robot!r}: {len(qpos)} frames but the human clip has {human.num_frames}")
        slots, present = _slots(align, clip, robot) if align is not None else (None, None)
        tracks[robot] = RobotTrack(robot, recorded_robot(retarget, robot), qpos, slots, present, cosines.get(robot))
    rollouts = {} if rollout_feed is None else load_rollouts(pipeline, clip, chosen, rollout_feed)
    return ViewClip(clip, human, tracks, rollouts)


def load_rollouts(pipeline, clip: str, robots: list[str], feed: str) -> dict[str, RolloutTrack]:
    """``{name: RolloutTrack}`` of every evaluate tracking unit of ``robots`` on ``clip``."""
    from crossbfm.stages.evaluate import FEEDS, ROLLOUT_FILE, TRACKING

    if feed not in FEEDS:
        raise ConfigError(f"rollout feed {feed!r}: choose from {list(FEEDS)}")
    evaluate = _optional(pipeline, "evaluate")
    if evaluate is None:
        raise ConfigError("rollouts need the evaluate stage built: run `pipeline run --until evaluate` first")
    units = [u for u in evaluate.unit_names if u.endswith(f"__{TRACKING}") and u.split("__")[0] in robots]
    if not units:
        raise ConfigError(f"the evaluate stage has no tracking rollouts of robots {robots}; units: {evaluate.unit_names}")
    rollouts = {}
    for unit in units:
        robot, conditioning, seed, _ = unit.split("__")
        unit_feed = feed if conditioning == "latent" else "reference"
        directory = evaluate.unit_dir(unit)
        with np.load(directory / "reference.npz") as reference, np.load(directory / ROLLOUT_FILE) as executed:
            clips = [str(c) for c in reference["clip_names"]]
            if clip not in clips:
                raise InputError(f"{directory}: clip {clip!r} was not evaluated for robot {robot!r} (skipped?); evaluated: {clips}")
            c = clips.index(clip)
            starts = np.append(reference["clip_start"], len(reference["joint_pos"]))
            rows = slice(int(starts[c]), int(starts[c + 1]))
            qpos = executed[f"qpos_{unit_feed}"][rows].astype(np.float64)
            joint_ref = reference["joint_pos"][rows]
            rate_hz = float(reference["rate_hz"][0])
        per_clip = json.loads((directory / "metrics.json").read_text())["feeds"][unit_feed]["per_clip"]
        fell = next(bool(r["fell"]) for r in per_clip if r["clip"] == clip)  # not a step cap's end
        # rows without a scored step are NaN: before the first (the reset already advanced the
        # reference), from the fall on, after a step cap, and the last frame
        finite = np.isfinite(qpos).all(axis=1)
        first = int(np.argmax(finite)) if finite.any() else len(qpos)
        end = first + (int(np.argmin(finite[first:])) if not finite[first:].all() else len(qpos) - first)
        name = unit_name(robot, conditioning, seed, unit_feed)
        rollouts[name] = RolloutTrack(
            name,
            robot,
            rate_hz,
            first,
            qpos[first:end],
            np.abs(qpos[first:end, 7:] - joint_ref[first:end]).mean(axis=1),
            fell=fell,
        )
    return rollouts


def _optional(pipeline, stage: str) -> StageEntry | None:
    """The stage's current entry, or ``None`` where it is not built (or not in the graph)."""
    if stage not in pipeline.graph.names or not pipeline.graph[stage].implemented:
        return None
    return pipeline.entry(stage)


__all__ = ["RobotTrack", "RolloutTrack", "ViewClip", "load_rollouts", "load_view_clip", "read_robot_qpos", "robots_of"]
