"""Versioned dataset releases built from the store.

Public API::

    from crossbfm.release import build_release, verify_release
    result = build_release(pipeline, "crossbfm-v1", Path("releases"))
    verify_release(result.manifest_path, result.release_dir)   # IntegrityError if anything changed

Also :func:`crossbfm.release.motion_npz.motion_arrays` / ``write_npz`` (the mjlab / BeyondMimic
motion layout) and :mod:`crossbfm.release.kinematics` (body poses and velocities by MuJoCo).
CLI: ``pipeline release NAME [--dir releases] [--manifests manifests]``, ``pipeline verify manifests/NAME.json --dir releases/NAME``.
"""

from __future__ import annotations

from crossbfm.release.build import ReleaseResult, build_release
from crossbfm.release.manifest import release_problems, verify_release

__all__ = ["ReleaseResult", "build_release", "release_problems", "verify_release"]
