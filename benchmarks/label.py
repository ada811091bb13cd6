"""Label-stage throughput on CPU: G1 observation building, backward map B, fb-offline training.

Each figure is shown next to its peer, measured in the same run:

* observation building, frames/s: the builder (one MuJoCo kinematics pass per frame, every
  observation term vectorised over frames) vs the straightforward per-frame build
  (``mj_objectVelocity`` per body, terms per frame); their outputs are compared too;
* B, frames/s: batched evaluation (4096 rows) vs one frame per call;
* fb-offline training on the default corpus (the embedded synthetic corpus, ~10.5 min, retargeted
  onto the G1 by the pipeline in ``--workspace``, cached there, else in a temp dir): seconds, vs the
  corpus' motion duration, with the trained model's quality (F.B future-state ranking AUC,
  behaviour classification of validation clips by nearest training-behaviour centroid).

    python benchmarks/label.py [--fb-steps N] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def naive_observations(builder, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """The peer: per-frame MuJoCo queries and per-frame terms."""
    import mujoco

    from crossbfm.rotations import heading_quat, quat_conj, quat_mul, quat_rotate, quat_to_tangent_normal

    m, d = builder.model, mujoco.MjData(builder.model)
    torso = m.body(builder.config.head_parent_body).id
    offset = np.asarray(builder.config.head_offset_m)
    spatial = np.zeros(6)
    rows = []
    for t in range(len(qpos)):
        d.qpos[:], d.qvel[:] = qpos[t], qvel[t]
        mujoco.mj_forward(m, d)
        pos, quat, lin, ang = [], [], [], []
        for body in range(1, m.nbody):
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, body, spatial, 0)
            pos.append(d.xpos[body].copy())
            quat.append(d.xquat[body].copy())
            ang.append(spatial[:3].copy())
            lin.append(spatial[3:].copy())
        head = d.xpos[torso] + quat_rotate(d.xquat[torso], offset)
        pos.append(head)
        quat.append(d.xquat[torso].copy())
        ang.append(ang[torso - 1])
        lin.append(lin[torso - 1] + np.cross(ang[torso - 1], head - d.xpos[torso]))
        root = qpos[t, 3:7] / np.linalg.norm(qpos[t, 3:7])
        heading_inv = quat_conj(heading_quat(root))
        ang_root = (
            quat_rotate(root, qvel[t, 3:6]) if builder.config.root_angular_velocity_frame == "world" else qvel[t, 3:6]
        )
        gravity = quat_rotate(quat_conj(root), np.array([0.0, 0.0, -1.0]))
        terms = [
            qpos[t, 7:] - np.asarray(builder.config.default_dof_pos_rad),
            qvel[t, 6:],
            gravity,
            ang_root,
            qpos[t, 2:3],
        ]
        terms += [np.concatenate([quat_rotate(heading_inv, p - pos[0]) for p in pos[1:]])]
        terms += [np.concatenate([quat_to_tangent_normal(quat_mul(heading_inv, q)) for q in quat])]
        terms += [np.concatenate([quat_rotate(heading_inv, v) for v in lin])]
        terms += [np.concatenate([quat_rotate(heading_inv, w) for w in ang])]
        rows.append(np.concatenate(terms))
    return np.asarray(rows, dtype=np.float32)


def rate(function, frames: int, repeats: int = 3) -> tuple[float, object]:
    """(frames per second of the best of ``repeats`` runs, last result)."""
    best, result = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        best = min(best, time.perf_counter() - start)
    return frames / best, result


def default_corpus(workspace: Path):
    """(clip -> (behaviour, split, RobotMotion)) of the default corpus retargeted onto the G1."""
    from crossbfm.datasets.catalog import read_catalog
    from crossbfm.datasets.robot_motion import read_robot_motion
    from crossbfm.pipeline import open_pipeline
    from crossbfm.pipeline.stage import unit_name

    pipeline = open_pipeline(workspace, overrides={"retarget.robots": ["g1"]})
    pipeline.run(until="retarget")
    catalog = read_catalog(pipeline.entry("ingest").file("catalog.json"))
    retarget = pipeline.entry("retarget")
    return {
        clip: (
            entry.info.behaviour,
            entry.split,
            read_robot_motion(retarget.unit_dir(unit_name(clip, "g1")) / "motion.mcap"),
        )
        for clip, entry in catalog.items()
    }


def behaviour_accuracy(source, corpus) -> float:
    """Validation frames classified by the nearest training-behaviour centroid of their B latents."""
    latents = {clip: source.motion_latents(m.qpos, m.qvel) for clip, (_, _, m) in corpus.items()}
    behaviours = sorted({b for b, _, _ in corpus.values()})
    centroids = np.stack(
        [
            np.concatenate([latents[c] for c, (b, s, _) in corpus.items() if b == name and s == "train"]).mean(axis=0)
            for name in behaviours
        ]
    )
    hits = total = 0
    for clip, (behaviour, split, _) in corpus.items():
        if split == "validation":
            predicted = np.argmax(latents[clip] @ centroids.T, axis=1)
            hits += int(np.sum(predicted == behaviours.index(behaviour)))
            total += len(predicted)
    return hits / max(total, 1)


def main() -> None:
    import torch
    from rich.console import Console
    from rich.table import Table

    from crossbfm.bfm.base import TorchBackwardSource
    from crossbfm.bfm.fb_offline import FBTrainingConfig, TransitionCorpus, future_ranking_auc, train_fb
    from crossbfm.bfm.g1_obs import G1ObservationBuilder
    from crossbfm.bfm.networks import BackwardModel
    from crossbfm.stages.label import LabelParams

    defaults = LabelParams()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, default=None, help="pipeline workspace to keep (default: a temp dir)")
    parser.add_argument("--fb-steps", type=int, default=defaults.fb_steps)
    parser.add_argument("--fb-batch-size", type=int, default=defaults.fb_batch_size)
    parser.add_argument("--threads", type=int, default=defaults.threads)
    parser.add_argument("--peer-frames", type=int, default=600, help="frames for the slow per-frame peers")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory(prefix="crossbfm-label-bench-") as tmp:
        corpus = default_corpus(args.workspace or Path(tmp))
    motions = [m for _, _, m in corpus.values()]
    qpos = np.concatenate([m.qpos for m in motions])
    qvel = np.concatenate([m.qvel for m in motions])
    builder = G1ObservationBuilder()
    obs_rate, obs = rate(lambda: builder.build(qpos, qvel), len(qpos))
    n = min(args.peer_frames, len(qpos))
    naive_rate, naive_obs = rate(lambda: naive_observations(builder, qpos[:n], qvel[:n]), n, repeats=1)
    obs_diff = float(np.abs(naive_obs - obs[:n]).max())

    source = TorchBackwardSource("untrained", BackwardModel(), builder, threads=args.threads)
    b_rate, _ = rate(lambda: source.backward(obs), len(obs))
    single_rate, _ = rate(lambda: [source.backward(obs[i : i + 1]) for i in range(n)], n, repeats=1)

    start = time.perf_counter()
    train_clips = [(c, m.qpos, m.qvel, m.fps) for c, (_, s, m) in corpus.items() if s == "train"]
    fb_corpus = TransitionCorpus.from_motions(builder, train_clips)
    corpus_s = time.perf_counter() - start
    config = FBTrainingConfig(steps=args.fb_steps, batch_size=args.fb_batch_size, threads=args.threads)
    start = time.perf_counter()
    model, losses = train_fb(fb_corpus, config, show_progress=True)
    train_s = time.perf_counter() - start
    motion_s = sum(m.num_frames / m.fps for _, m in ((c, mm) for c, (_, _, mm) in corpus.items()))
    train_motion_s = sum(len(q) / fps for _, q, _, fps in train_clips)
    auc = future_ranking_auc(model, fb_corpus, defaults.fb_ranking_horizon_steps, num_pairs=4096, seed=0)
    trained = TorchBackwardSource("fb-offline", model.backward, builder, threads=args.threads)
    untrained_acc = behaviour_accuracy(source, corpus)
    trained_acc = behaviour_accuracy(trained, corpus)

    figures = {
        "threads": args.threads,
        "corpus_frames_30fps": int(len(qpos)),
        "corpus_motion_s": round(motion_s, 1),
        "obs_build_frames_per_s": round(obs_rate),
        "obs_build_naive_frames_per_s": round(naive_rate),
        "obs_build_speedup": round(obs_rate / naive_rate, 1),
        "obs_build_max_abs_diff_vs_naive": obs_diff,
        "backward_frames_per_s": round(b_rate),
        "backward_single_frame_per_s": round(single_rate),
        "backward_speedup": round(b_rate / single_rate, 1),
        "label_frames_per_s": round(1.0 / (1.0 / obs_rate + 1.0 / b_rate)),
        "fb_corpus_build_s": round(corpus_s, 2),
        "fb_train_motion_s": round(train_motion_s, 1),
        "fb_train_states_50hz": int(len(fb_corpus.obs)),
        "fb_steps": args.fb_steps,
        "fb_batch_size": args.fb_batch_size,
        "fb_train_s": round(train_s, 1),
        "fb_train_s_per_motion_min": round(train_s / (train_motion_s / 60.0), 2),
        "fb_ms_per_step": round(1000 * train_s / max(args.fb_steps, 1), 1),
        "fb_final_fb_loss": round(losses["fb_loss"], 3),
        "fb_future_ranking_auc": round(auc, 3),
        "behaviour_accuracy_validation_trained": round(trained_acc, 3),
        "behaviour_accuracy_validation_untrained": round(untrained_acc, 3),
    }
    table = Table(title=f"label stage on CPU ({args.threads} thread(s)); default corpus {motion_s / 60:.1f} min")
    for column in ("measure", "toolkit", "peer", "ratio"):
        table.add_column(column, justify="right" if column != "measure" else "left")
    table.add_row(
        "observation build (frames/s)",
        f"{obs_rate:,.0f}",
        f"{naive_rate:,.0f} (per-frame)",
        f"{obs_rate / naive_rate:.1f}x",
    )
    table.add_row(
        "B forward (frames/s)", f"{b_rate:,.0f}", f"{single_rate:,.0f} (1 frame/call)", f"{b_rate / single_rate:.1f}x"
    )
    table.add_row("label = build + B (frames/s)", f"{figures['label_frames_per_s']:,}", "", "")
    table.add_row(
        "FB training (s)", f"{train_s:.1f}", f"{train_motion_s:.0f} s of motion", f"{train_s / train_motion_s:.2f} s/s"
    )
    table.add_row("F.B future-state ranking AUC", f"{auc:.3f}", "0.5 (chance)", "")
    table.add_row("behaviour accuracy (validation)", f"{trained_acc:.3f}", f"{untrained_acc:.3f} (untrained B)", "")
    Console().print(table)
    print(f"max |toolkit - per-frame| observation difference: {obs_diff:.2e}")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
