"""A generated latent stream in the viewer: latent cosine panels over the stream's timeline.

A stream is a labels-schema MCAP (``pipeline generate``). Panels, each per frame:

* ``/stream/frame_cosine``: cosine to the previous frame (1 = no change; the stream's smoothness);
* ``/stream/mode_cosine/<mode>``: cosine to the nearest real latent of each behaviour (the label
  stage's latents of the clips whose names give that mode), so one sees which behaviour the
  stream resembles, frame by frame. Shown where the label stage is built.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crossbfm.errors import ConfigError


@dataclass(frozen=True)
class ViewStream:
    """One latent stream and its per-frame panels (``T`` frames)."""

    name: str
    fps: float
    frame_cosine: np.ndarray  # (T,), frame 0 is 1
    mode_cosine: dict[str, np.ndarray]  # {mode: (T,)}

    @property
    def num_frames(self) -> int:
        return len(self.frame_cosine)


def _unit(latents: np.ndarray) -> np.ndarray:
    latents = np.asarray(latents, np.float64)
    return latents / np.maximum(np.linalg.norm(latents, axis=1, keepdims=True), 1e-12)


def load_view_stream(pipeline, path: Path) -> ViewStream:
    """The stream at ``path`` and, where the pipeline's label stage is built, the per-mode panels."""
    from crossbfm.bfm.labels_io import read_labels_metadata, read_latent_labels
    from crossbfm.flow.dataset import clip_mode
    from crossbfm.stages.label import LABELS_FILE

    if not Path(path).is_file():
        raise ConfigError(f"--stream {path}: no such file")
    z = _unit(read_latent_labels(path))
    meta = read_labels_metadata(path)
    frame_cosine = np.concatenate([[1.0], np.einsum("td,td->t", z[1:], z[:-1])])
    label = pipeline.entry("label") if "label" in pipeline.graph.names else None
    real: dict[str, list[np.ndarray]] = {}
    for clip in label.unit_names if label is not None else []:
        mode = clip_mode(clip)
        if mode is not None:
            real.setdefault(mode, []).append(read_latent_labels(label.unit_dir(clip) / LABELS_FILE))
    mode_cosine = {mode: (z @ _unit(np.concatenate(parts)).T).max(axis=1) for mode, parts in sorted(real.items())}
    return ViewStream(meta.get("clip", Path(path).stem), float(meta["fps"]), frame_cosine, mode_cosine)


def blueprint(view: ViewStream):
    import rerun.blueprint as rrb

    panels = [rrb.TimeSeriesView(origin="/stream/frame_cosine", name="cosine to the previous frame")]
    if view.mode_cosine:
        panels.append(rrb.TimeSeriesView(origin="/stream/mode_cosine", name="nearest-real cosine per mode"))
    return rrb.Blueprint(rrb.Vertical(*panels), collapse_panels=True)


def log_stream(rec, view: ViewStream) -> None:
    import rerun as rr

    from crossbfm.viewer.recording import FRAME_TIMELINE, TIME_TIMELINE

    frames = np.arange(view.num_frames)
    indexes = [rr.TimeColumn(FRAME_TIMELINE, sequence=frames), rr.TimeColumn(TIME_TIMELINE, duration=frames / view.fps)]
    series = {
        "/stream/frame_cosine": view.frame_cosine,
        **{f"/stream/mode_cosine/{m}": c for m, c in view.mode_cosine.items()},
    }
    for path, values in series.items():
        rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))
