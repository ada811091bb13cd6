"""Side-by-side rerun viewer of a clip: the human and every robot on one timeline.

Public API::

    from crossbfm.viewer import load_view_clip, show_clip
    view = load_view_clip(pipeline, clip="walk1_subject1", robots=("g1", "t1"))
    show_clip(view, save=Path("walk.rrd"))   # or save=None: a viewer where a display exists

``pipeline view [--clip C] [--robots R ...] [--save out.rrd]`` is the CLI (:mod:`crossbfm.viewer.cli`);
``pipeline view --stream F.mcap`` shows a generated latent stream (:mod:`crossbfm.viewer.stream`).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import lazy_loader

from crossbfm.paths import console_script

if TYPE_CHECKING:
    from crossbfm.viewer.data import ViewClip
    from crossbfm.viewer.stream import ViewStream

# the data loaders (numpy, MCAP) load on first use: the CLI imports this package to register `view`
__getattr__ = lazy_loader.attach(
    __name__,
    submod_attrs={"data": ["RobotTrack", "ViewClip", "load_view_clip"], "stream": ["ViewStream", "load_view_stream"]},
)[0]

APPLICATION_ID = "crossbfm_view"


def display_available() -> bool:
    """Whether a viewer window can open here (an X11 / Wayland display, or macOS / Windows)."""
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def default_save_path(view: ViewClip) -> Path:
    return Path(f"{view.clip}.rrd")


def show_clip(view: ViewClip, save: Path | None = None) -> Path | None:
    """Log ``view``; write it to ``save`` (or, without a display, to ``<clip>.rrd``) or spawn a viewer.

    Returns the ``.rrd`` written, or ``None`` when a viewer was spawned.
    """
    from crossbfm.viewer.recording import blueprint, log_view

    return show_recording(view.clip, blueprint(view), lambda rec: log_view(rec, view), save, default_save_path(view))


def show_stream(view: ViewStream, save: Path | None = None) -> Path | None:
    """A generated latent stream's panels, like :func:`show_clip` (default file ``<stream>.rrd``)."""
    from crossbfm.viewer.stream import blueprint, log_stream

    return show_recording(view.name, blueprint(view), lambda rec: log_stream(rec, view), save, Path(f"{view.name}.rrd"))


def show_recording(
    recording_id: str, layout, log: Callable[[object], None], save: Path | None, default_path: Path
) -> Path | None:
    """Run ``log(rec)`` into a new recording: saved to ``save`` (or, without a display, to
    ``default_path``) through a temporary file, or streamed to a spawned viewer (returns ``None``)."""
    import rerun as rr

    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    if save is None and display_available():
        viewer = console_script("rerun")  # this environment's viewer, found without an activated PATH
        rr.spawn(default_blueprint=layout, recording=rec, executable_path=str(viewer) if viewer.is_file() else None)
        log(rec)
        rec.flush()
        return None
    path = Path(save) if save is not None else default_path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    rec.save(tmp, default_blueprint=layout)
    log(rec)
    rec.flush()
    rec.disconnect()
    os.replace(tmp, path)
    return path


__all__ = [
    "APPLICATION_ID",
    "RobotTrack",
    "ViewClip",
    "ViewStream",
    "display_available",
    "load_view_clip",
    "load_view_stream",
    "show_clip",
    "show_recording",
    "show_stream",
]
