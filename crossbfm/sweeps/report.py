"""The corruption sweep's tables (CSV, Markdown) and plot (PNG), from the units' metrics.

One row per grid point, ``clean`` first. Columns (:data:`COLUMNS`):

* ``alignment``: validation mean cosine of the corrupted robot's prediction to z* at zero phase;
* ``phase_cosine``: the cosine once each clip is back-shifted by its own phase (the per-clip scan);
  ``clips_recovered`` of ``clips``: validation clips whose injected timing offset (0 for the joint
  corruptions, delta for ``shift``, each clip's draw for ``clip_offset``) the per-clip scan found
  exactly; ``clip_phase_histogram``: the per-clip phases as ``offset:count`` (frames);
* ``phase_offset_global_frames`` / ``phase_cosine_global``: the single offset of the whole corpus
  and the cosine there;
* ``gap_remaining``: ``(alignment - random) / (clean - random)``, the share of the clean-versus-random
  gap left (1 = unharmed, 0 = chance level); ``random`` is the random-latent baseline;
* training regime only: ``alignment_clean_input`` (the retrained encoder on the robot's clean
  clips) and ``alignment_others_mean`` (the other, clean robots);
* :data:`TRACKING_COLUMNS` (deployment regime, where a tracker of the robot exists): the
  latent-conditioned tracker's closed-loop joint MAE [rad], ``mpjpe_local`` [m] and fall rate on
  the validation clips when fed the encoder's latents on the corrupted input, and the paper's gap
  closed ``(random - inferred) / (random - oracle)``; the oracle (z*) and random (one direction
  held per clip) joint MAEs are the same on every row.

``corruption_clips.csv`` holds every clip of every point: injected offset, phase found, cosine there.
"""

from __future__ import annotations

import csv
import io
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from crossbfm.sweeps.corruptions import CORRUPTION_KINDS, MAGNITUDE_UNITS

TRACKING_COLUMNS = (
    "tracking_joint_mae_rad",
    "tracking_gap_closed",
    "tracking_mpjpe_local_m",
    "tracking_fall_rate",
    "tracking_joint_mae_oracle_rad",
    "tracking_joint_mae_random_rad",
)
COLUMNS = (
    "corruption",
    "kind",
    "magnitude",
    "magnitude_unit",
    "robot",
    "regime",
    "alignment",
    "alignment_random",
    "phase_cosine",
    "clips_recovered",
    "clips",
    "clip_phase_histogram",
    "phase_offset_global_frames",
    "phase_cosine_global",
    "gap_remaining",
    "alignment_clean_input",
    "alignment_others_mean",
) + TRACKING_COLUMNS
CLIP_COLUMNS = ("corruption", "clip", "offset_injected_frames", "phase_offset_frames", "phase_cosine")
MARKDOWN_HIDDEN = ("kind", "robot", "regime", "magnitude_unit", "clips") + TRACKING_COLUMNS[2:]
AXIS_NAMES = {
    "bias": "per-joint bias",
    "noise": "Gaussian noise sigma",
    "shift": "timing offset delta",
    "clip_offset": "per-clip offset bound k",
}
ORACLE_FEED, RANDOM_FEED, INFERRED_FEED = "oracle", "random_held", "encoder"


def gap_closed(random: float, oracle: float, inferred: float) -> float | None:
    """The paper's gap closed ``(random - inferred) / (random - oracle)`` of three joint MAEs;
    ``None`` where oracle and random tie (no gap to close)."""
    return (random - inferred) / (random - oracle) if abs(random - oracle) > 1e-12 else None


def phase_histogram(offsets: Mapping[str, int]) -> str:
    """Per-clip phases as ``offset:count`` in offset order, e.g. ``-2:1 0:5 3:2``."""
    return " ".join(f"{offset}:{count}" for offset, count in sorted(Counter(offsets.values()).items()))


def sweep_rows(
    points: Sequence[Mapping[str, Any]], tracking: Mapping[str, Mapping[str, Any]] | None = None
) -> list[dict[str, Any]]:
    """Table rows (``clean`` first, then the grid order) with ``gap_remaining`` and the tracking columns.

    Args:
        points: The grid points' metrics (``point.json``).
        tracking: ``{corruption: tracking metrics}`` where trackers were rolled out; the ``clean``
            entry carries the oracle and random feeds the gap closed is measured against.
    """
    clean = next((p for p in points if p["kind"] == "clean"), None)
    if clean is None:
        raise ValueError("the sweep table needs the 'clean' point")
    tracking = tracking or {}
    baselines = tracking.get("clean", {}).get("feeds", {})
    oracle = baselines.get(ORACLE_FEED, {}).get("joint_mae_rad")
    random = baselines.get(RANDOM_FEED, {}).get("joint_mae_rad")
    gap = clean["alignment"] - clean["alignment_random"]
    rows = []
    for point in [clean] + [p for p in points if p is not clean]:
        row = {column: point.get(column) for column in COLUMNS}
        row["magnitude_unit"] = MAGNITUDE_UNITS[point["kind"]].format(**point)
        row["gap_remaining"] = (point["alignment"] - point["alignment_random"]) / gap if gap > 0 else None
        row["clip_phase_histogram"] = phase_histogram(point["clip_phase_offsets"])
        inferred = tracking.get(point["corruption"], {}).get("feeds", {}).get(INFERRED_FEED)
        if inferred is not None:
            row["tracking_joint_mae_rad"] = inferred["joint_mae_rad"]
            row["tracking_mpjpe_local_m"] = inferred["mpjpe_local_m"]
            row["tracking_fall_rate"] = inferred["fall_rate"]
            row["tracking_joint_mae_oracle_rad"], row["tracking_joint_mae_random_rad"] = oracle, random
            if oracle is not None and random is not None:
                row["tracking_gap_closed"] = gap_closed(random, oracle, inferred["joint_mae_rad"])
        rows.append(row)
    return rows


def clip_rows(points: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per point x validation clip: the offset injected, the phase found and the cosine there."""
    return [
        {
            "corruption": point["corruption"],
            "clip": clip,
            "offset_injected_frames": point["clip_offsets_injected"][clip],
            "phase_offset_frames": offset,
            "phase_cosine": point["clip_phase_cosines"][clip],
        }
        for point in points
        for clip, offset in point["clip_phase_offsets"].items()
    ]


def _cell(value: Any, digits: int) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def write_table_csv(rows: Sequence[Mapping[str, Any]], path: Path, columns: Sequence[str] = COLUMNS) -> None:
    """``columns`` (default :data:`COLUMNS`), floats with 6 decimals, empty cells for missing values."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows([[_cell(row[c], 6) for c in columns] for row in rows])
    path.write_text(buffer.getvalue())


def write_table_markdown(rows: Sequence[Mapping[str, Any]], path: Path, tracking_note: str) -> None:
    """A Markdown table of the main columns (floats with 4 decimals) and a legend.

    Args:
        tracking_note: What the tracking columns hold: the tracker and its budget, or why they are
            empty ("no tracker ...").
    """
    shown = [c for c in COLUMNS if c not in MARKDOWN_HIDDEN]
    first = rows[0]
    lines = [
        f"# Retarget-corruption sweep: robot `{first['robot']}`, {first['regime']} regime",
        "",
        "Alignment = validation mean cosine to z* of the corrupted robot at zero phase; phase_cosine = the "
        "cosine once each clip is back-shifted by its own phase (per-clip scan), clips_recovered = clips "
        "whose injected offset that scan found exactly, clip_phase_histogram = per-clip phases as "
        "offset:count [frames]; phase_offset_global_frames / phase_cosine_global = one offset for the whole "
        "corpus; gap_remaining = (alignment - random) / (clean - random).",
        "",
        f"Tracking: {tracking_note}",
        "",
        "| " + " | ".join(shown) + " |",
        "|" + "---|" * len(shown),
    ]
    for row in rows:
        cells = {
            **row,
            "magnitude": f"{row['magnitude']:g} {row['magnitude_unit']}".strip(),
            "clips_recovered": f"{row['clips_recovered']}/{row['clips']}",
        }
        lines.append("| " + " | ".join(_cell(cells[c], 4) for c in shown) + " |")
    path.write_text("\n".join(lines) + "\n")


def write_plot(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """Alignment against magnitude, one panel per corruption kind, clean and random levels marked.

    Rendered with matplotlib's Agg canvas (no pyplot, no global state); the PNG carries no
    software/date metadata, so equal rows give identical bytes.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    clean = rows[0]
    figure = Figure(figsize=(9.0, 6.5), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, 2).ravel()
    for ax, kind in zip(axes, CORRUPTION_KINDS, strict=True):
        points = sorted(
            [(0.0, clean["alignment"])] + [(r["magnitude"], r["alignment"]) for r in rows if r["kind"] == kind]
        )
        ax.plot([m for m, _ in points], [a for _, a in points], marker="o", color="tab:blue", label="corrupted")
        ax.axhline(clean["alignment"], color="tab:green", linestyle="--", linewidth=1, label="clean")
        ax.axhline(clean["alignment_random"], color="tab:red", linestyle=":", linewidth=1, label="random latent")
        unit = next((r["magnitude_unit"] for r in rows if r["kind"] == kind), MAGNITUDE_UNITS[kind].split()[-1])
        ax.set_xlabel(f"{AXIS_NAMES[kind]} [{unit}]")
        ax.set_ylabel("alignment (cosine to z*)")
        ax.set_title(kind)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower left", fontsize=8)
    figure.suptitle(f"Corruption sweep: robot {clean['robot']}, {clean['regime']} regime")
    figure.tight_layout()
    figure.savefig(path, format="png", metadata={"Software": None})


def describe_budget(budget: Mapping[str, Any]) -> str:
    """A tracker's training budget in words, marked as a smoke budget below the paper's iterations."""
    from crossbfm.evaluate.report import PAPER_ITERATIONS

    text = (
        f"{budget['num_envs']} envs x {budget['iterations']} iterations = {budget['env_steps']:,} env steps, "
        f"{budget['device']}"
    )
    if budget["iterations"] < PAPER_ITERATIONS:
        text += f"; a smoke budget, the paper trains {PAPER_ITERATIONS:,} iterations x 4,096 envs"
    return text
