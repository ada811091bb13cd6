"""What a cached run reuses from the last one without re-reading: code fingerprints and intact units.

Both are kept in the workspace's file-digest cache (``file_cache.json``, a
:class:`~crossbfm.pipeline.fingerprint.FileDigestCache`) under the stat signatures (size, mtime,
ctime, inode) of the files they were computed from, and recomputed as soon as one differs:

* a stage's code fingerprint, over the source of every module of its closure and every folder
  holding one (a folder changes when a module is added or removed, which can change what an
  import names);
* a published unit that checked out (its ``unit.json`` valid, every output matching its sha256),
  over its ``unit.json`` and the outputs its stage's manifest lists for it.

Planning imports this module, stages do not: it is outside every stage's code fingerprint.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path

from crossbfm.pipeline import fingerprint
from crossbfm.pipeline.fingerprint import AstCache, FileDigestCache, stat_signature

_PACKAGE_DIR = Path(__file__).resolve().parents[1]
_INTACT = "checked out"


class ReuseCache(FileDigestCache):
    """A workspace's file-digest cache that also remembers results only once they are known good."""

    def remembered(self, key: str, signatures: dict[str, list[int]]) -> str | None:
        """The value remembered under ``key`` with exactly these files' ``signatures`` (:func:`signatures`):
        ``None`` once a file is added, dropped or changed."""
        entry = self._get(key)
        if isinstance(entry, list) and len(entry) == 2 and isinstance(entry[0], str) and entry[1] == signatures:
            return entry[0]
        return None

    def remember(self, key: str, value: str, signatures: dict[str, list[int]]) -> None:
        """Keep ``value`` under ``key`` with the files' ``signatures`` (:func:`signatures`)."""
        self._put(key, [value, signatures])


def signatures(files: Iterable[Path]) -> dict[str, list[int]] | None:
    """``{file: stat signature}``; ``None`` when one is missing."""
    try:
        return {str(f): stat_signature(os.stat(f)) for f in files}
    except OSError:
        return None


def source_file(module: str) -> Path:
    """The source file of ``module`` (one that :func:`crossbfm.pipeline.fingerprint.code_modules`
    names), located by importlib's finders as an import would find it."""
    spec = importlib.util.find_spec(module)
    return Path(spec.origin).resolve()


def code_fingerprint(module: str, ast_cache: AstCache, cache: FileDigestCache) -> str:
    """:func:`crossbfm.pipeline.fingerprint.code_fingerprint` of ``module``, reused from ``cache``
    while the sources of its closure and their folders are unchanged."""

    def compute() -> tuple[str, list[Path]]:
        digest = fingerprint.code_fingerprint(module, ast_cache)
        files = [source_file(name) for name in fingerprint.code_modules(module)]
        return digest, sorted({*files, *(f.parent for f in files)})

    # the key names where the module and crossbfm are: another checkout is other code
    where = getattr(sys.modules.get(module), "__file__", None)
    return cache.digest(f"code {module} at {where} with {_PACKAGE_DIR}", compute)


def checked_out(cache: ReuseCache, key: str, files: list[Path], check: Callable[[], list[str]]) -> list[str]:
    """``check()``'s problems, ``[]`` without calling it while ``files`` are as they were when it
    last found none (then remembered under ``key``)."""
    before = signatures(files)  # taken before the check: a write while it reads changes them
    if before and cache.remembered(key, before) == _INTACT:
        return []
    problems = check()
    if not problems and before is not None:
        cache.remember(key, _INTACT, before)
    return problems
