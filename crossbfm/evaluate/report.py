"""The evaluate stage's report: paper-style tables as Markdown and CSV, each with its budget.

Tracking (per robot, validation clips): the joint-conditioned tracker, the latent-conditioned one
fed z* (oracle), ẑ (encoder) and the random baselines; Δ_cond = latent − joint joint MAE, and the
paper's gap closed = (random − inferred) / (random − oracle) with the held random direction as
"random". Generalisation: joint MAE of z* and ẑ on train vs validation clips, and the validation
− train difference. Goal reaching: joint MAE to the goal pose over the last second before each
switch with ẑ_goal vs random latents, falls and the peak joint acceleration during the on-sphere
transitions. Encoder variants (closed loop): the latent-conditioned tracker fed each variant's
streaming ẑ instead of the unified encoder's, with its gap closed against the tracking unit's
oracle and random runs, its cost relative to the unified ẑ (variant / unified joint MAE − 1) and
the share of the unified ẑ's gap closed it retains; bidirectional variants are listed as not
applicable (not causal). Probe: validation pose errors decoded from z*, ẑ and random z. A CPU smoke
budget is stated as such on every table.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path

from crossbfm.sweeps.report import gap_closed

PAPER_ITERATIONS = 30_000


def _budget(budget: Mapping) -> str:
    text = f"{budget['num_envs']} envs x {budget['iterations']} iterations = {budget['env_steps']:,} env steps, {budget['device']}"
    if budget["iterations"] < PAPER_ITERATIONS:
        text += f" (smoke budget; the paper trains {PAPER_ITERATIONS:,} iterations x 4,096 envs)"
    return text


def _tracking_budget(unit: Mapping) -> str:
    """A tracking or variant unit's tracker budget, and the per-clip step cap it was scored under."""
    cap = unit.get("max_steps_per_clip")
    return _budget(unit["budget"]) + (f"; scored on the first {cap} control steps of each clip" if cap else "")


def _fmt(value, digits: int = 4) -> str:
    if value is None:
        return ""
    return str(value) if isinstance(value, int) else f"{value:.{digits}f}"


def tracking_rows(rows: Mapping[str, Mapping], split: str) -> list[dict]:
    """One row per robot x seed: joint vs latent (each feed), Δ_cond and gap closed on ``split``."""
    by_robot: dict[tuple[str, str], dict] = {}
    for m in rows.values():
        if "feeds" not in m or "encoder_variant" in m:
            continue
        robot, _, seed = m["tracker"].split("__")
        row = by_robot.setdefault((robot, seed), {"robot": robot, "seed": seed, "budget": _tracking_budget(m)})
        for feed, splits in m["feeds"].items():
            figures = splits.get(split) or {}
            key = "joint" if m["conditioning"] == "joint" else f"latent_{feed}"
            for metric in ("joint_mae_rad", "mpjpe_local_m", "fall_rate"):
                row[f"{key}_{metric}"] = figures.get(metric)
    out = []
    for row in by_robot.values():
        joint = row.get("joint_joint_mae_rad")
        for feed in ("oracle", "encoder"):
            latent = row.get(f"latent_{feed}_joint_mae_rad")
            row[f"delta_cond_{feed}_rad"] = None if joint is None or latent is None else latent - joint
        row["gap_closed"] = _gap_closed(row, row.get("latent_encoder_joint_mae_rad"))
        out.append(row)
    return out


def _gap_closed(tracking_row: Mapping, inferred: float | None) -> float | None:
    """(random − inferred) / (random − oracle) against a tracking row's held random and z* runs."""
    random, oracle = (tracking_row.get(f"latent_{f}_joint_mae_rad") for f in ("random_held", "oracle"))
    return None if None in (random, oracle, inferred) else gap_closed(random, oracle, inferred)


NOT_CAUSAL = "not applicable (not causal)"


def variant_rows(rows: Mapping[str, Mapping], split: str, not_causal_variants: Sequence[str] = ()) -> list[dict]:
    """One row per robot x seed x encoder variant: the latent-conditioned tracker fed the variant's ẑ
    on ``split``, beside the unified ẑ's figures of the same tracker (its tracking unit).

    ``tracking_cost`` = variant / unified joint MAE − 1 (0.05: 5 % worse tracking);
    ``gap_retained`` = the variant's gap closed / the unified ẑ's. ``not_causal_variants`` get one
    row per latent-conditioned tracker saying :data:`NOT_CAUSAL`.
    """
    baselines = {(r["robot"], r["seed"]): r for r in tracking_rows(rows, split)}
    out = []
    for m in rows.values():
        variant = m.get("encoder_variant")
        if variant is None:
            continue
        robot, _, seed = m["tracker"].split("__")
        figures = m["feeds"]["encoder"].get(split) or {}
        base = baselines.get((robot, seed), {})
        mae, unified = figures.get("joint_mae_rad"), base.get("latent_encoder_joint_mae_rad")
        closed, unified_closed = _gap_closed(base, mae), base.get("gap_closed")
        fraction = variant["data_fraction"]
        out.append(
            {
                "robot": robot,
                "seed": seed,
                "variant": variant["name"],
                "trained_on": ",".join(variant["train_robots"]),
                "data": "all" if fraction is None else f"{fraction:g}",
                "encoder_budget": f"H {variant['hidden']}, {variant['optimizer_steps']} optimizer steps "
                f"({variant['epochs']} epochs)",
                "budget": _tracking_budget(m),
                "joint_mae_rad": mae,
                "mpjpe_local_m": figures.get("mpjpe_local_m"),
                "fall_rate": figures.get("fall_rate"),
                "gap_closed": closed,
                "unified_joint_mae_rad": unified,
                "unified_gap_closed": unified_closed,
                "tracking_cost": None if mae is None or not unified else mae / unified - 1.0,
                "gap_retained": None if closed is None or not unified_closed else closed / unified_closed,
                "status": "tracked",
            }
        )
    latent_trackers = sorted(key for key, row in baselines.items() if "latent_oracle_joint_mae_rad" in row)
    out += [
        {"robot": robot, "seed": seed, "variant": name, "status": NOT_CAUSAL}
        for robot, seed in latent_trackers
        for name in not_causal_variants
    ]
    return sorted(out, key=lambda r: (r["robot"], r["seed"], r["variant"]))


def generalisation_rows(rows: Mapping[str, Mapping]) -> list[dict]:
    """One row per robot x seed: latent-conditioned joint MAE with z* and ẑ on train vs validation clips."""
    train = {(r["robot"], r["seed"]): r for r in tracking_rows(rows, "train")}
    out = []
    for row in tracking_rows(rows, "validation"):
        seen = train.get((row["robot"], row["seed"]), {})
        out_row = {"robot": row["robot"], "seed": row["seed"], "budget": row["budget"]}
        for feed in ("oracle", "encoder"):
            key = f"latent_{feed}_joint_mae_rad"
            trained, held_out = seen.get(key), row.get(key)
            out_row |= {f"{feed}_train_rad": trained, f"{feed}_validation_rad": held_out}
            out_row[f"{feed}_gap_rad"] = None if trained is None or held_out is None else held_out - trained
        out.append(out_row)
    return out


def goal_rows(rows: Mapping[str, Mapping]) -> list[dict]:
    """One row per robot x seed: goal reaching with ẑ_goal vs random latents."""
    out = []
    for m in rows.values():
        if "goal" not in m:
            continue
        robot, _, seed = m["tracker"].split("__")
        goal = m["goal"]
        row = {
            "robot": robot,
            "seed": seed,
            "budget": _budget(m["budget"]),
            "schedule": f"{goal['num_goals']} goals in {goal['sequences']} sequences, {goal['goal_steps']} steps each, "
            f"{goal['transition_steps']}-step transitions, MAE over the last {goal['window_steps']} steps",
            "standing_joint_mae_rad": goal["standing_joint_mae_rad"],
        }
        for feed, figures in goal["feeds"].items():
            for metric in (
                "joint_mae_rad",
                "scored_goals",
                "fall_rate",
                "peak_joint_acc_rad_s2",
                "mean_peak_joint_acc_rad_s2",
            ):
                row[f"{feed}_{metric}"] = figures[metric]
        out.append(row)
    return out


def probe_rows(rows: Mapping[str, Mapping]) -> list[dict]:
    out = []
    for m in rows.values():
        if "probe" not in m:
            continue
        row = {"robot": m["robot"], "probe_epochs": m["probe_epochs"]}
        for feed, errors in m["probe"].items():
            row[f"{feed}_joint_mae_rad"] = errors["joint_mae_rad"]
            row[f"{feed}_key_body_mae_m"] = errors["key_body_mae_m"]
        out.append(row)
    return out


def reward_rows(rows: Mapping[str, Mapping]) -> list[dict]:
    """One row per robot x seed: source vs target normalised return per category, mean and gain."""
    out = []
    for m in rows.values():
        if "reward" not in m:
            continue
        robot, _, seed = m["tracker"].split("__")
        summary = m["reward"].get("summary", {})
        row = {"robot": robot, "seed": seed, "budget": _budget(m["budget"]) if "budget" in m else ""}
        for category, figures in summary.items():
            row[f"{category}_source"] = figures["source"]
            row[f"{category}_target"] = figures["target"]
            row[f"{category}_tasks"] = figures["tasks"]
        row["gain"] = summary.get("mean", {}).get("gain")
        row["hold_steps"] = m["reward"].get("hold_steps")
        row["not_prompted"] = ", ".join(m["reward"].get("not_prompted", []))
        row["not_applicable"] = ", ".join(m["reward"].get("not_applicable", []))
        out.append(row)
    return out


def _table(rows: list[dict], columns: list[tuple[str, str]]) -> list[str]:
    lines = ["| " + " | ".join(title for _, title in columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = [row.get(key) if isinstance(row.get(key), str) else _fmt(row.get(key)) for key, _ in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


TRACKING_COLUMNS = [
    ("robot", "robot"),
    ("joint_joint_mae_rad", "joint-cond. MAE [rad]"),
    ("latent_oracle_joint_mae_rad", "latent z* MAE"),
    ("latent_encoder_joint_mae_rad", "latent ẑ MAE"),
    ("latent_random_held_joint_mae_rad", "random z MAE"),
    ("latent_random_shuffled_joint_mae_rad", "shuffled z* MAE"),
    ("delta_cond_encoder_rad", "Δ_cond (ẑ − joint)"),
    ("gap_closed", "gap closed"),
    ("joint_mpjpe_local_m", "joint mpjpe_local [m]"),
    ("latent_encoder_mpjpe_local_m", "latent ẑ mpjpe_local"),
    ("joint_fall_rate", "joint falls"),
    ("latent_encoder_fall_rate", "latent ẑ falls"),
]
GENERALISATION_COLUMNS = [
    ("robot", "robot"),
    ("oracle_train_rad", "z* train MAE [rad]"),
    ("oracle_validation_rad", "z* validation MAE"),
    ("oracle_gap_rad", "z* validation − train"),
    ("encoder_train_rad", "ẑ train MAE"),
    ("encoder_validation_rad", "ẑ validation MAE"),
    ("encoder_gap_rad", "ẑ validation − train"),
]
GOAL_COLUMNS = [
    ("robot", "robot"),
    ("encoder_joint_mae_rad", "ẑ_goal MAE to goal [rad]"),
    ("random_joint_mae_rad", "random z MAE"),
    ("standing_joint_mae_rad", "standing pose MAE"),
    ("encoder_fall_rate", "ẑ_goal falls"),
    ("random_fall_rate", "random z falls"),
    ("encoder_scored_goals", "ẑ_goal goals scored"),
    ("encoder_peak_joint_acc_rad_s2", "ẑ_goal peak joint acc. [rad/s²]"),
    ("encoder_mean_peak_joint_acc_rad_s2", "ẑ_goal mean transition peak"),
    ("random_peak_joint_acc_rad_s2", "random z peak joint acc."),
]
VARIANT_COLUMNS = [
    ("robot", "robot"),
    ("variant", "encoder variant"),
    ("trained_on", "trained on"),
    ("data", "data"),
    ("encoder_budget", "encoder budget"),
    ("joint_mae_rad", "ẑ MAE [rad]"),
    ("mpjpe_local_m", "ẑ mpjpe_local [m]"),
    ("fall_rate", "ẑ falls"),
    ("gap_closed", "gap closed"),
    ("unified_joint_mae_rad", "unified ẑ MAE"),
    ("unified_gap_closed", "unified gap closed"),
    ("tracking_cost", "cost vs unified (MAE ratio − 1)"),
    ("gap_retained", "gap retained (vs unified)"),
    ("status", "status"),
]
PROBE_COLUMNS = [
    ("robot", "robot"),
    ("oracle_joint_mae_rad", "z* joints [rad]"),
    ("encoder_joint_mae_rad", "ẑ joints"),
    ("random_joint_mae_rad", "random joints"),
    ("oracle_key_body_mae_m", "z* key bodies [m]"),
    ("encoder_key_body_mae_m", "ẑ key bodies"),
    ("random_key_body_mae_m", "random key bodies"),
]


def write_report(rows: Mapping[str, Mapping], out_dir: Path, not_causal_variants: Sequence[str] = ()) -> dict:
    """Write ``report.md`` and ``report.csv`` (one CSV row per table row, a ``table`` column); return a summary.

    ``not_causal_variants``: encoder variants that cannot stream (listed, not tracked)."""
    lines = ["# CrossBFM evaluation", ""]
    csv_rows: list[dict] = []
    for split in ("validation", "train"):
        table = tracking_rows(rows, split)
        if not table:
            continue
        budgets = sorted({r["budget"] for r in table})
        lines += [f"## Tracking, {split} clips", "", "Trackers: " + "; ".join(budgets) + ".", ""]
        lines += _table(table, TRACKING_COLUMNS) + [""]
        csv_rows += [{"table": f"tracking_{split}", **r} for r in table]
    generalisation = generalisation_rows(rows)
    if generalisation:
        lines += ["## Generalisation (latent-conditioned tracking, train vs validation clips)", ""]
        lines += ["Trackers: " + "; ".join(sorted({r["budget"] for r in generalisation})) + ".", ""]
        lines += _table(generalisation, GENERALISATION_COLUMNS) + [""]
        csv_rows += [{"table": "generalisation", **r} for r in generalisation]
    goals = goal_rows(rows)
    if goals:
        lines += ["## Goal reaching (joint MAE to the goal just before each switch; 50 steps = 1 s)", ""]
        lines += ["From standing; " + "; ".join(sorted({r["schedule"] for r in goals})) + ".", ""]
        lines += ["Trackers: " + "; ".join(sorted({r["budget"] for r in goals})) + ".", ""]
        lines += _table(goals, GOAL_COLUMNS) + [""]
        csv_rows += [{"table": "goal", **r} for r in goals]
    rewards = reward_rows(rows)
    if rewards:
        categories = sorted(
            {k[: -len("_source")] for r in rewards for k in r if k.endswith("_source")}, key=lambda c: c != "mean"
        )
        columns = [("robot", "robot")]
        for category in categories:
            columns += [(f"{category}_source", f"{category} source"), (f"{category}_target", f"{category} target")]
        columns += [
            ("gain", "gain (target − source)"),
            ("not_prompted", "not prompted (no cached frame rewarded)"),
            ("not_applicable", "not applicable (no arm tips / knees)"),
        ]
        holds = ", ".join(str(h) for h in sorted({r["hold_steps"] for r in rewards if r["hold_steps"]}))
        lines += [f"## Reward prompting (normalised return, second half of a {holds}-step hold)", ""]
        lines += ["Trackers: " + "; ".join(sorted({r["budget"] for r in rewards})) + ".", ""]
        lines += _table(rewards, columns) + [""]
        csv_rows += [{"table": "reward", **r} for r in rewards]
    for split in ("validation", "train"):
        table = variant_rows(rows, split, not_causal_variants)
        if not table:
            continue
        lines += [f"## Encoder variants, closed-loop tracking ({split} clips)", ""]
        lines += [
            "The latent-conditioned tracker fed each variant's streaming causal ẑ instead of the unified "
            "encoder's; gap closed against the same tracker's z* and held random direction. A leave-one-robot-out "
            "variant is tracked on its held-out robot only. Bidirectional variants cannot stream causally "
            f"and are {NOT_CAUSAL}.",
            "",
        ]
        budgets = sorted({r["budget"] for r in table if "budget" in r})
        if budgets:
            lines += ["Trackers: " + "; ".join(budgets) + ".", ""]
        lines += _table(table, VARIANT_COLUMNS) + [""]
        csv_rows += [{"table": f"variants_{split}", **r} for r in table]
    probe = probe_rows(rows)
    if probe:
        lines += ["## Decoding probe (validation clips, no policy)", ""]
        lines += [f"Decoder trained {probe[0]['probe_epochs']} epochs on the train clips' z*.", ""]
        lines += _table(probe, PROBE_COLUMNS) + [""]
        csv_rows += [{"table": "probe", **r} for r in probe]
    (out_dir / "report.md").write_text("\n".join(lines))
    fields = sorted({k for r in csv_rows for k in r}, key=lambda k: (k != "table", k))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields)
    writer.writeheader()
    writer.writerows(csv_rows)
    (out_dir / "report.csv").write_text(buffer.getvalue())
    validation = tracking_rows(rows, "validation")
    return {
        "report": "report.md",
        "gap_closed": {r["robot"]: r["gap_closed"] for r in validation},
        "delta_cond_encoder_rad": {r["robot"]: r["delta_cond_encoder_rad"] for r in validation},
        "probe": {r["robot"]: {k: v for k, v in r.items() if k.endswith("_mae_rad")} for r in probe},
        "reward_gain": {r["robot"]: r["gain"] for r in rewards},
        "goal_joint_mae_rad": {r["robot"]: r.get("encoder_joint_mae_rad") for r in goals},
        "variant_gap_closed": {
            f"{r['robot']}__{r['variant']}": r["gap_closed"]
            for r in variant_rows(rows, "validation")
            if r["status"] == "tracked"
        },
    }


def write_learning_curves(tracker_entry, path: Path) -> None:
    """Tracking reward (mean of the tracking terms) and episode length per PPO iteration, one line
    per tracker, from each tracker's ``curves.mcap``; a PNG without software/date metadata."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from crossbfm.datasets.mcap_io import McapReader
    from crossbfm.tracker.task import TRACKING_TERMS
    from crossbfm.tracker.train import CURVES_TOPIC

    figure = Figure(figsize=(10.0, 4.0), dpi=100)
    FigureCanvasAgg(figure)
    reward_axes, length_axes = figure.subplots(1, 2)
    for unit in tracker_entry.unit_names:
        with McapReader(tracker_entry.unit_dir(unit) / "curves.mcap") as curves:
            terms = curves.channel_metadata(CURVES_TOPIC)["reward_terms"].split(",")
            rows = curves.read_arrays(CURVES_TOPIC)
        columns = [terms.index(t) for t in TRACKING_TERMS]
        reward = np.asarray(rows["reward_terms"]).reshape(len(rows["iteration"]), -1)[:, columns].mean(-1)
        reward_axes.plot(rows["env_steps"], reward, marker=".", label=unit)
        length_axes.plot(rows["env_steps"], rows["episode_length_s"], marker=".", label=unit)
    reward_axes.set_xlabel("env steps")
    reward_axes.set_ylabel("tracking reward (mean of terms, 1 = exact)")
    length_axes.set_xlabel("env steps")
    length_axes.set_ylabel("episode length [s]")
    for axes in (reward_axes, length_axes):
        axes.grid(alpha=0.3)
    reward_axes.legend(fontsize=7)
    figure.suptitle("Tracker learning curves")
    figure.tight_layout()
    figure.savefig(path, format="png", metadata={"Software": None})
