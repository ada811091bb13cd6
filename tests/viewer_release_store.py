"""A small real store for the viewer and release tests: the whole pipeline on a tiny configuration.

4 synthetic clips (walk and run, 2 each: 2 train, 2 validation) of 4 s at 30 fps, retargeted onto
G1 and T1, aligned, labelled by a briefly trained fb-offline source and encoded by a one-epoch
encoder: about 25 s on one core. Built once per test process (both test files share it).
"""

from __future__ import annotations

from pathlib import Path

OVERRIDES = {
    "ingest.duration_s": 72.0,
    "ingest.clips_per_behaviour": 2,
    "ingest.clips": ("walk*", "run*"),
    "retarget.robots": ("g1", "t1"),
    "label.fb_steps": 20,
    "label.fb_batch_size": 64,
    "label.fb_forward_hidden_dim": 64,
    "encoder.epochs": 1,
    "encoder.hidden": 32,
    "encoder.layers": 1,
    "encoder.heads": 2,
    "encoder.batch_windows": 4,
}
ROBOTS = ("g1", "t1")
_BUILT: dict[Path, object] = {}


def small_store(workspace: Path):
    """The :class:`crossbfm.pipeline.Pipeline` of a built tiny store in ``workspace`` (memoised)."""
    import crossbfm.pipeline as pipeline

    if workspace not in _BUILT:
        pipeline.run(until="encoder", workspace=workspace, overrides=OVERRIDES, jobs=1)
        _BUILT[workspace] = pipeline.open_pipeline(workspace, overrides=OVERRIDES)
    return _BUILT[workspace]
