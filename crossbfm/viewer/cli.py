"""``pipeline view``: the rerun side-by-side viewer of one clip from the store."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crossbfm.errors import ConfigError
from crossbfm.pipeline.cli_options import ConfigFile, Sets, Workspace, open_from_options
from crossbfm.pipeline.store import DEFAULT_WORKSPACE


def view(
    clip: Annotated[str | None, typer.Option(help="Clip to show (default: the first ingested clip).")] = None,
    robots: Annotated[list[str] | None, typer.Option("--robots", "-r", help="Robots to show: repeat or comma-separate (default: all retargeted).")] = None,
    save: Annotated[Path | None, typer.Option(help="Write the recording to this .rrd instead of opening a viewer.")] = None,
    rollout: Annotated[str | None, typer.Option(help="Also show each robot's evaluated trackers beside it: the latent-conditioned ones fed this latent (oracle, encoder, random_held, random_shuffled) and the joint-conditioned ones.")] = None,
    stream: Annotated[Path | None, typer.Option(help="Show this generated latent stream (pipeline generate) instead of a clip.")] = None,
    workspace: Workspace = DEFAULT_WORKSPACE,
    config: ConfigFile = None,
    set_: Sets = None,
) -> None:
    """Show the human and every robot posed per frame, side by side in rerun (an .rrd without a display); or a generated latent stream."""
    from crossbfm.viewer import load_view_clip, load_view_stream, show_clip, show_stream

    pipeline = open_from_options(workspace, config, set_)
    if stream is not None:
        if clip is not None or robots or rollout is not None:
            raise ConfigError("--stream shows a latent stream alone; drop --clip, --robots and --rollout")
        stream_view = load_view_stream(pipeline, stream)
        written = show_stream(stream_view, save)
        where = f"saved {written}" if written else "opened in the rerun viewer"
        modes = ", ".join(stream_view.mode_cosine) or "none (label stage not built)"
        typer.echo(f"stream {stream_view.name}: {stream_view.num_frames} frames, mode panels: {modes}; {where}")
        return
    chosen = tuple(name for value in robots or () for name in value.split(",") if name)
    clip_view = load_view_clip(pipeline, clip, chosen, rollout_feed=rollout)
    written = show_clip(clip_view, save)
    where = f"saved {written}" if written else "opened in the rerun viewer"
    shown = ", ".join([*clip_view.robots, *clip_view.rollouts])
    typer.echo(f"clip {clip_view.clip}: {clip_view.num_frames} frames, human + {shown}; {where}")


def register(app: typer.Typer) -> None:
    app.command("view")(view)
