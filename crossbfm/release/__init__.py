"""Versioned dataset releases built from the store.

Public API::

    from crossbfm.release import ReleaseParams, build_release, verify_release
    result = build_release(pipeline, "crossbfm-v1", Path("releases"), params=ReleaseParams(npz_rate_hz=50.0))
    verify_release(result.manifest_path, result.release_dir)   # IntegrityError if anything changed

The NPZ motions (mjlab / BeyondMimic layout, written by :func:`crossbfm.release.motion_npz.write_npz`)
are :func:`crossbfm.datasets.reference_motion.resample_motion` references at ``npz_rate_hz``.
CLI: ``pipeline release NAME [--dir releases] [--manifests manifests] [--npz-rate-hz 50]``,
``pipeline verify manifests/NAME.json --dir releases/NAME``.
"""

import lazy_loader

# Loaded on first use: the CLI imports this package to register its commands.
__getattr__, __dir__, __all__ = lazy_loader.attach(
    __name__,
    submod_attrs={
        "build": ["ReleaseParams", "ReleaseResult", "build_release"],
        "manifest": ["release_problems", "verify_release"],
    },
)
