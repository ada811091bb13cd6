"""``pipeline release NAME [--dir OUT] [--npz-rate-hz 50]``; ``pipeline verify MANIFEST [--dir RELEASE]`` dispatches to
:func:`verify_release_command` (the store's ``verify`` command, given a release manifest)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crossbfm.pipeline.cli_options import ConfigFile, Sets, Workspace, open_from_options
from crossbfm.pipeline.store import DEFAULT_WORKSPACE

DEFAULT_RELEASE_DIR = Path("releases")
DEFAULT_MANIFEST_DIR = Path("manifests")


def release(
    name: Annotated[str, typer.Argument(help="Release name (crossbfm-v1): the folder and manifests/NAME.json.")],
    out_dir: Annotated[Path, typer.Option("--dir", help="Where the release folder NAME/ goes.")] = DEFAULT_RELEASE_DIR,
    manifest_dir: Annotated[
        Path, typer.Option("--manifests", help="Where NAME.json goes (the committed manifests/).")
    ] = DEFAULT_MANIFEST_DIR,
    npz_rate_hz: Annotated[
        float | None,
        typer.Option(
            "--npz-rate-hz",
            help="Rate [Hz] of the NPZ motions: the consumer's control rate [default: the reference-motion rate, mjlab's 50].",
        ),
    ] = None,
    workspace: Workspace = DEFAULT_WORKSPACE,
    config: ConfigFile = None,
    set_: Sets = None,
) -> None:
    """Build a versioned dataset (MCAP corpus, latents, BeyondMimic NPZ, configs, splits, metrics) from the store."""
    from crossbfm.release.build import ReleaseParams, build_release

    params = ReleaseParams() if npz_rate_hz is None else ReleaseParams(npz_rate_hz=npz_rate_hz)
    result = build_release(open_from_options(workspace, config, set_), name, out_dir, manifest_dir, params)
    typer.echo(
        f"release {result.name}: {len(result.clips)} clips x {len(result.robots)} robots ({', '.join(result.robots)}), "
        f"{result.frames} frames per robot ({params.npz_rate_hz:g} Hz NPZ motions), {result.files} files, {result.bytes:,} bytes\n"
        f"  folder   {result.release_dir}\n  manifest {result.manifest_path}"
    )


def default_release_dir(manifest: Path) -> Path:
    """The folder a manifest describes when ``--dir`` is not given: ``releases/NAME`` beside the
    ``manifests/`` folder holding ``NAME.json`` (the CLI defaults), else ``OUT/NAME`` for a manifest
    at ``OUT/manifests/NAME.json`` (the library default)."""
    beside = manifest.parent.parent / DEFAULT_RELEASE_DIR / manifest.stem
    return beside if beside.is_dir() else manifest.parent.parent / manifest.stem


def verify_release_command(manifest: Path, release_dir: Path | None = None) -> None:
    """Re-hash the release against its manifest; raises ``IntegrityError`` (exit 4) naming each bad file."""
    from crossbfm.release.manifest import verify_release

    folder = release_dir if release_dir is not None else default_release_dir(manifest)
    count = verify_release(manifest, folder)
    typer.echo(f"release {folder}: all {count} files match {manifest}")


def register(app: typer.Typer) -> None:
    app.command("release")(release)
