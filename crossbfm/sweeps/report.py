"""The corruption sweep's tables (CSV, Markdown) and plot (PNG), from the units' metrics.

One row per grid point, ``clean`` first. Columns (:data:`COLUMNS`):

* ``alignment``: validation mean cosine of the corrupted robot's prediction to z* at zero phase;
* ``phase_offset_frames`` / ``phase_cosine``: the phase scan's best offset and the cosine there;
* ``gap_remaining``: ``(alignment - random) / (clean - random)``, the share of the clean-versus-random
  gap left (1 = unharmed, 0 = chance level); ``random`` is the random-latent baseline;
* training regime only: ``alignment_clean_input`` (the retrained encoder on the robot's clean
  clips) and ``alignment_others_mean`` (the other, clean robots);
* :data:`TRACKING_COLUMNS`: closed-loop tracking figures, empty until the tracker / evaluate stages
  exist; a unit whose metrics carry these keys fills them.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from crossbfm.sweeps.corruptions import CORRUPTION_KINDS, MAGNITUDE_UNITS

TRACKING_COLUMNS = ("tracking_success_rate", "tracking_error_m")
COLUMNS = (
    "corruption",
    "kind",
    "magnitude",
    "magnitude_unit",
    "robot",
    "regime",
    "alignment",
    "alignment_random",
    "phase_offset_frames",
    "phase_cosine",
    "gap_remaining",
    "alignment_clean_input",
    "alignment_others_mean",
) + TRACKING_COLUMNS
AXIS_NAMES = {
    "bias": "per-joint bias",
    "noise": "Gaussian noise sigma",
    "shift": "timing offset delta",
    "clip_offset": "per-clip offset bound k",
}


def sweep_rows(points: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Table rows (``clean`` first, then the grid order) with ``gap_remaining`` filled in."""
    clean = next((p for p in points if p["kind"] == "clean"), None)
    if clean is None:
        raise ValueError("the sweep table needs the 'clean' point")
    gap = clean["alignment"] - clean["alignment_random"]
    rows = []
    for point in [clean] + [p for p in points if p is not clean]:
        row = {column: point.get(column) for column in COLUMNS}
        row["magnitude_unit"] = MAGNITUDE_UNITS[point["kind"]].format(**point)
        row["gap_remaining"] = (point["alignment"] - point["alignment_random"]) / gap if gap > 0 else None
        rows.append(row)
    return rows


def _cell(value: Any, digits: int) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def write_table_csv(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """All :data:`COLUMNS`, floats with 6 decimals, empty cells for missing values."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    writer.writerows([[_cell(row[c], 6) for c in COLUMNS] for row in rows])
    path.write_text(buffer.getvalue())


def write_table_markdown(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """A Markdown table of the main columns (floats with 4 decimals) and a legend."""
    shown = [c for c in COLUMNS if c not in ("kind", "robot", "regime", "magnitude_unit")]
    first = rows[0]
    lines = [
        f"# Retarget-corruption sweep: robot `{first['robot']}`, {first['regime']} regime",
        "",
        "Alignment = validation mean cosine to z* of the corrupted robot; phase = best offset of the phase "
        "scan (frames) and the cosine there; gap_remaining = (alignment - random) / (clean - random). "
        f"Tracking columns ({', '.join(TRACKING_COLUMNS)}) are filled once closed-loop trackers exist.",
        "",
        "| " + " | ".join(shown) + " |",
        "|" + "---|" * len(shown),
    ]
    for row in rows:
        cells = {**row, "magnitude": f"{row['magnitude']:g} {row['magnitude_unit']}".strip()}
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
