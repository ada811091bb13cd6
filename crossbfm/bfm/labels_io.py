"""Latent labels MCAP (``labels.mcap``): the source model's latent of every frame of one clip.

Contents:

* channel ``/labels/latent`` (:data:`LATENT_FRAME`): one message per frame of the human clip's
  timeline at ``log_time = round(frame * 1e9 / fps)`` ns, holding ``z = proj(B(o_t^G1))`` (d floats,
  norm sqrt(d)). Every robot's aligned frame ``t`` carries the label of G1 frame ``t``.
* metadata ``crossbfm.labels``: clip, source model, z_dim, fps, frames, source checkpoint sha256.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from crossbfm.datasets.human_mcap import frame_log_time_ns
from crossbfm.datasets.mcap_io import Field, McapReader, McapWriter, MessageType
from crossbfm.errors import InputError

LATENT_TOPIC = "/labels/latent"
LATENT_FRAME = MessageType(
    "crossbfm.labels.LatentFrame",
    (
        Field("frame", "int64", doc="frame index on the human clip's timeline"),
        Field("z", "float", repeated=True, doc="(d,) latent proj(B(o_t)) on the sphere of radius sqrt(d)"),
    ),
    doc="Source-BFM latent label of one frame.",
)


def write_latent_labels(
    path: str | Path, latents: np.ndarray, fps: float, metadata: Mapping[str, str], start_frame: int = 0
) -> None:
    """Write latents (T, d) of clip frames ``start_frame .. start_frame + T - 1`` (atomic, byte-deterministic)."""
    latents = np.asarray(latents, dtype=np.float32)
    if latents.ndim != 2 or len(latents) == 0:
        raise InputError(f"{path}: latent labels must be (T, d) with T >= 1, got {latents.shape}")
    frames = start_frame + np.arange(len(latents), dtype=np.int64)
    with McapWriter(path) as out:
        out.add_channel(LATENT_TOPIC, LATENT_FRAME, {"fps": repr(float(fps)), "z_dim": str(latents.shape[1])})
        out.write_frames(LATENT_TOPIC, frame_log_time_ns(frames, fps), frame=frames, z=latents)
        out.add_metadata(
            "crossbfm.labels",
            {
                **{k: str(v) for k, v in metadata.items()},
                "fps": repr(float(fps)),
                "frames": str(len(latents)),
                "start_frame": str(start_frame),
                "z_dim": str(latents.shape[1]),
            },
        )


def read_latent_labels(path: str | Path) -> np.ndarray:
    """Latents (T, d) float32 of every labelled frame, in frame order (row 0 = ``start_frame``)."""
    with McapReader(path) as mcap_in:
        arrays = mcap_in.read_arrays(LATENT_TOPIC)
        meta = mcap_in.metadata("crossbfm.labels")
    expected = int(meta["start_frame"]) + np.arange(int(meta["frames"]))
    frames = arrays.get("frame", np.zeros(0, dtype=np.int64))
    if not np.array_equal(frames, expected):
        raise InputError(
            f"{path}: clip {meta.get('clip')!r}: latent labels hold {len(frames)} frames, expected "
            f"{len(expected)} consecutive frames from {meta['start_frame']}"
        )
    return np.asarray(arrays["z"], dtype=np.float32)


def read_labels_metadata(path: str | Path) -> dict[str, str]:
    with McapReader(path) as mcap_in:
        return mcap_in.metadata("crossbfm.labels")
