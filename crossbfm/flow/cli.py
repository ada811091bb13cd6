"""``pipeline generate``: sample a latent stream from the flow stage into a labels-schema MCAP.

The stream is written with :func:`crossbfm.bfm.labels_io.write_latent_labels` (channel
``/labels/latent``, one message per frame at the corpus frame rate, metadata ``crossbfm.labels``),
so whatever reads a clip's ``labels.mcap`` (the trackers, :func:`read_latent_labels`) reads it
unchanged. The generator's own settings go into the same metadata record.
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Annotated

import typer

from crossbfm.errors import ConfigError
from crossbfm.pipeline.cli_options import ConfigFile, Graph, Sets, Workspace, open_from_options
from crossbfm.pipeline.store import DEFAULT_WORKSPACE


def generate(
    out: Annotated[Path, typer.Option("--out", help="The latent stream to write (.mcap, the labels' schema).")],
    mode: Annotated[
        str | None, typer.Option(help="Behaviour to generate (a mode the model was trained on; default: none).")
    ] = None,
    seconds: Annotated[float, typer.Option(min=0.0, help="Length of the stream [s] at the corpus frame rate.")] = 10.0,
    history_from: Annotated[
        str | None, typer.Option(help="Continue from the last 16 latents of this clip (label stage).")
    ] = None,
    guidance: Annotated[
        float, typer.Option(help="Classifier-free guidance weight (1: conditional model alone).")
    ] = 2.5,
    steps: Annotated[int, typer.Option(min=1, help="Euler steps per chunk.")] = 20,
    seed: Annotated[int, typer.Option(help="Seed of the sampling noise.")] = 0,
    workspace: Workspace = DEFAULT_WORKSPACE,
    config: ConfigFile = None,
    set_: Sets = None,
    graph: Graph = None,
) -> None:
    """Sample a latent stream from the flow model (mode and/or history condition) for the trackers."""
    from crossbfm.bfm.labels_io import read_latent_labels, write_latent_labels
    from crossbfm.determinism import DeterministicTorch
    from crossbfm.flow.checkpoint import load_flow
    from crossbfm.flow.run import FLOW_FILE
    from crossbfm.flow.sampling import StreamRequest, generate_streams
    from crossbfm.stages.encoder import read_split
    from crossbfm.stages.flow import UNIT
    from crossbfm.stages.label import LABELS_FILE

    pipeline = open_from_options(workspace, config, set_, graph)
    entry = pipeline.entry("flow")
    if entry is None:
        raise ConfigError("no flow entry for this configuration: run `pipeline run --until flow` first")
    _, _, fps = read_split(pipeline.entry("ingest").file("catalog.json"))
    frames = round(seconds * fps)
    if frames < 1:
        raise ConfigError(f"--seconds {seconds} gives no frame at {fps} fps")
    history = None
    if history_from is not None:
        label = pipeline.entry("label")
        clips = label.unit_names if label is not None else []
        if history_from not in clips:
            close = difflib.get_close_matches(history_from, clips, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f"; clips: {', '.join(clips)}"
            raise ConfigError(f"--history-from {history_from!r} is not a clip of the label stage{hint}")
        history = read_latent_labels(label.unit_dir(history_from) / LABELS_FILE)
    threads = int(entry.params["threads"])
    with DeterministicTorch(threads):
        model = load_flow(entry.unit_dir(UNIT) / FLOW_FILE)
        model.config.mode_index(mode)  # an unknown mode fails here, naming the known ones
        stream = generate_streams(
            model, [StreamRequest(mode=mode, history=history)], frames, seed=seed, steps=steps, guidance=guidance
        )[0]
    metadata = {
        "clip": f"generated_{mode or 'unconditional'}",
        "source": "flow",
        "flow_key": entry.key,
        "mode": mode or "",
        "history_from": history_from or "",
        "guidance": repr(float(guidance)),
        "steps": str(steps),
        "seed": str(seed),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    write_latent_labels(out, stream, fps, metadata)
    typer.echo(
        f"wrote {out}: {frames} frames ({frames / fps:.2f} s at {fps:g} fps), mode {mode or 'none'}, guidance {guidance:g}"
    )


def register(app: typer.Typer) -> None:
    app.command("generate")(generate)
