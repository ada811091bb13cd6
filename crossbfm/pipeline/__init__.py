"""The content-hashed stage engine: ``run``, ``status``, ``show``, ``verify``, ``gc``.

>>> import crossbfm.pipeline as pipeline
>>> report = pipeline.run(until="encoder", workspace=".crossbfm")  # doctest: +SKIP

Names are loaded on first use, so stage modules can import :mod:`crossbfm.pipeline.stage`
without pulling in the engine (which imports every stage).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "run": "crossbfm.pipeline.api",
    "status": "crossbfm.pipeline.api",
    "show": "crossbfm.pipeline.api",
    "verify": "crossbfm.pipeline.api",
    "gc": "crossbfm.pipeline.api",
    "open_pipeline": "crossbfm.pipeline.api",
    "Pipeline": "crossbfm.pipeline.engine",
    "RunReport": "crossbfm.pipeline.engine",
    "StageState": "crossbfm.pipeline.engine",
    "Params": "crossbfm.pipeline.stage",
    "Stage": "crossbfm.pipeline.stage",
    "StageContext": "crossbfm.pipeline.stage",
    "StageEntry": "crossbfm.pipeline.stage",
    "UnitSpec": "crossbfm.pipeline.stage",
    "unit_name": "crossbfm.pipeline.stage",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'crossbfm.pipeline' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
