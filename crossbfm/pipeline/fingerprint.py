"""Content fingerprints: code, library versions, files, and the keys built from them.

* Code: a stage's module plus every ``crossbfm`` module it imports, transitively (imports found in
  the AST anywhere in a module, including inside functions). Each module contributes the dump of
  its AST, so comments and formatting do not change keys but any code or docstring change does.
  Parsing and dumping ASTs is most of a cached run's planning time, so an :class:`AstCache` (one
  per workspace) keeps each module's AST digest and imports under the sha256 of its source: the
  source decides both exactly, for one Python version.
* Libraries: installed distribution versions, read from metadata without importing them.
* Files: sha256, streamed in 4 MiB blocks (hashlib releases the GIL and uses SHA-NI where present).
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import json
import os
import re
import sys
import uuid
from collections.abc import Callable, Iterable, Mapping
from functools import cache
from pathlib import Path

from crossbfm.errors import FingerprintError
from crossbfm.pipeline.stage import JSONValue, canonical_json

_BLOCK_BYTES = 4 << 20
ROOT_PACKAGE = "crossbfm"


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb", buffering=0) as f:
        # a 4 MiB buffer for a 1 kB file costs more than hashing it: size the buffer to the file
        buffer = bytearray(max(1, min(os.fstat(f.fileno()).st_size, _BLOCK_BYTES)))
        view = memoryview(buffer)
        while n := f.readinto(buffer):
            digest.update(view[:n])
    return digest.hexdigest()


def content_key(payload: JSONValue) -> str:
    """sha256 of the canonical JSON of ``payload``; non-JSON values raise instead of hashing to a placeholder."""
    try:
        return sha256_bytes(canonical_json(payload))
    except (TypeError, ValueError) as exc:
        raise FingerprintError(f"value cannot be hashed canonically: {exc}") from None


def library_versions(names: tuple[str, ...]) -> dict[str, str]:
    return {name: _library_version(name) for name in sorted(set(names))}


def _normalise(name: str) -> str:
    """A distribution name as in PEP 503 (``Mujoco_Warp`` and ``mujoco-warp`` are one name)."""
    return re.sub(r"[-_.]+", "-", name).lower()


@cache
def _installed_versions() -> dict[str, str]:
    """``{normalised name: version}`` of the wheels installed on ``sys.path``, from the names of
    their ``*.dist-info`` folders (one directory listing per path entry, where
    ``importlib.metadata.version`` parses each distribution's METADATA file). The first entry on
    the path wins, as for imports."""
    versions: dict[str, str] = {}
    for entry in sys.path:
        try:
            names = os.listdir(entry or ".")
        except OSError:
            continue
        for folder in names:
            if folder.endswith(".dist-info") and "-" in folder:
                name, _, version = folder[: -len(".dist-info")].rpartition("-")
                versions.setdefault(_normalise(name), version)
    return versions


@cache
def _library_version(name: str) -> str:
    """A distribution's version (memoised: stages share libraries); metadata is parsed only for
    a distribution not installed as a wheel (an egg or an editable install of another kind)."""
    version = _installed_versions().get(_normalise(name))
    if version is not None:
        return version
    from importlib import metadata  # here: importing it costs more than the look-ups above

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "absent"


_PACKAGE_DIR = Path(__file__).resolve().parents[1]


@cache
def _module_source(module: str) -> tuple[Path, str] | None:
    """Source of a module, located without importing it.

    crossbfm modules are looked up on disk (no parent package runs); modules of an extension
    package go through ``importlib.util.find_spec``.
    """
    if module.split(".")[0] == ROOT_PACKAGE:
        parts = module.split(".")[1:]
        candidates = [_PACKAGE_DIR.joinpath(*parts, "__init__.py")]
        if parts:
            candidates.insert(0, _PACKAGE_DIR.joinpath(*parts[:-1], parts[-1] + ".py"))
    else:
        try:
            spec = importlib.util.find_spec(module)
        except (ImportError, ValueError):
            return None
        candidates = [Path(spec.origin)] if spec is not None and spec.origin else []
    for path in candidates:
        if path.suffix == ".py" and path.is_file():
            return path, path.read_text(encoding="utf-8")
    return None


class _JsonCache:
    """Entries kept in a JSON file across processes; only a speed-up: a missing, damaged or
    other-Python file is an empty cache, entries of the wrong shape are recomputed, and a write
    that fails (a read-only workspace) is skipped."""

    _MAX_ENTRIES = 4096

    def __init__(self, path: Path | None = None):
        self.path = path
        self._entries: dict[str, object] = {}
        self._used: set[str] = set()
        self._dirty = False
        if path is not None:
            try:
                data = json.loads(path.read_text())
                if data.get("python") == sys.version and isinstance(data.get("entries"), dict):
                    self._entries = data["entries"]
            except (OSError, ValueError, AttributeError):
                pass

    def _get(self, key: str) -> object:
        self._used.add(key)
        return self._entries.get(key)

    def _put(self, key: str, entry: object) -> None:
        self._entries[key] = entry
        self._used.add(key)
        self._dirty = True

    def save(self) -> None:
        if not self._dirty or self.path is None or not self.path.parent.is_dir():
            return
        if len(self._entries) > self._MAX_ENTRIES:  # drop entries this process did not use
            self._entries = {k: v for k, v in self._entries.items() if k in self._used}
        tmp = self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex}.tmp")
        try:
            tmp.write_text(json.dumps({"python": sys.version, "entries": self._entries}, sort_keys=True))
            os.replace(tmp, self.path)
            self._dirty = False
        except OSError:
            tmp.unlink(missing_ok=True)


class AstCache(_JsonCache):
    """``(roots, module, source sha256) -> [AST digest, imported modules]``: the source decides both
    exactly, for one Python version."""

    def facts(self, key: str, compute) -> tuple[str, list[str]]:
        entry = self._get(key)
        if not _valid_facts(entry):
            entry = list(compute())
            self._put(key, entry)
        return entry[0], list(entry[1])


def stat_signature(st: os.stat_result) -> list[int]:
    """What stat caches compare: a write changes the ctime even when the mtime is put back, and a
    replaced file has a new inode."""
    return [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]


class FileDigestCache(_JsonCache):
    """``key -> (digest, {file: stat signature})`` for digests computed from a set of files (a robot
    model and the meshes it references): reused while every file's size, mtime, ctime and inode are
    unchanged, so a cached run does not re-read megabytes of meshes."""

    def digest(self, key: str, compute: Callable[[], tuple[str, Iterable[Path]]]) -> str:
        entry = self._get(key)
        if _valid_digest_entry(entry) and _signatures_match(entry[1]):
            return entry[0]
        digest, files = compute()
        try:
            self._put(key, [digest, {str(f): stat_signature(os.stat(f)) for f in files}])
        except OSError:  # a file vanished while hashing: do not cache
            pass
        return digest


def _valid_digest_entry(entry: object) -> bool:
    return (
        isinstance(entry, list)
        and len(entry) == 2
        and isinstance(entry[0], str)
        and isinstance(entry[1], dict)
        and all(isinstance(v, list) for v in entry[1].values())
    )


def _signatures_match(signatures: Mapping[str, list]) -> bool:
    try:
        return bool(signatures) and all(stat_signature(os.stat(f)) == sig for f, sig in signatures.items())
    except OSError:
        return False


_FILE_DIGESTS = FileDigestCache()


def file_digests() -> FileDigestCache:
    """The file-digest cache of the workspace being planned (a process-local one outside a pipeline)."""
    return _FILE_DIGESTS


def use_file_digests(cache: FileDigestCache) -> None:
    """Make ``cache`` (a workspace's) the one :func:`file_digests` returns."""
    global _FILE_DIGESTS
    _FILE_DIGESTS = cache


_NO_CACHE = AstCache()


def _valid_facts(entry: object) -> bool:
    """``[64-hex digest, [module names]]``: anything else in the file is recomputed."""
    return (
        isinstance(entry, list)
        and len(entry) == 2
        and isinstance(entry[0], str)
        and len(entry[0]) == 64
        and isinstance(entry[1], list)
        and all(isinstance(m, str) for m in entry[1])
    )


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def _imported_modules(module: str, path: Path, tree: ast.AST, roots: frozenset[str]) -> set[str]:
    """Modules of the ``roots`` packages named by import statements anywhere in ``tree``."""
    package = module if _is_package(path) else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")
                base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            found.add(base)
            # `from crossbfm.x import y` may import the submodule crossbfm.x.y
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return {m for m in found if m.split(".")[0] in roots}


def _module_facts(name: str, path: Path, source: str, roots: frozenset[str], ast_cache: AstCache):
    """(AST digest, sorted imported modules of ``roots``) of one module, through ``ast_cache``."""

    def compute() -> tuple[str, list[str]]:
        tree = ast.parse(source, filename=str(path))
        return sha256_bytes(ast.dump(tree).encode()), sorted(_imported_modules(name, path, tree, roots))

    key = "|".join([",".join(sorted(roots)), name, str(_is_package(path)), sha256_bytes(source.encode())])
    return ast_cache.facts(key, compute)


_CLOSURES: dict[str, dict[str, str]] = {}


def _module_closure(module: str, ast_cache: AstCache = _NO_CACHE) -> dict[str, str]:
    """AST hash of ``module`` and of every module it imports from crossbfm or from its own
    top-level package (an extension stage's package), transitively (memoised per process).

    Parent packages (whose ``__init__`` runs on import) contribute their own AST, but their
    imports are not followed: a package that re-exports its siblings would otherwise tie every
    module's key to all of them.
    """
    if module in _CLOSURES:
        return _CLOSURES[module]
    roots = frozenset({ROOT_PACKAGE, module.split(".")[0]})
    closure: dict[str, str] = {}
    followed: set[str] = set()
    pending = [(module, True)]
    while pending:
        name, follow = pending.pop()
        if (name in closure and (not follow or name in followed)) or (found := _module_source(name)) is None:
            continue  # `from crossbfm.x import function` also proposes "crossbfm.x.function"
        path, source = found
        closure[name], imports = _module_facts(name, path, source, roots, ast_cache)
        if follow:  # a module seen first as a parent may be imported for real later: follow it then
            followed.add(name)
            parts = name.split(".")
            pending.extend((".".join(parts[:i]), False) for i in range(1, len(parts)))
            pending.extend((m, True) for m in imports)
    _CLOSURES[module] = closure
    return closure


def code_fingerprint(module: str, ast_cache: AstCache = _NO_CACHE) -> str:
    """sha256 over the ASTs of ``module`` and every crossbfm module it imports, transitively."""
    return content_key(_module_closure(module, ast_cache))


def code_modules(module: str) -> list[str]:
    """The module names that :func:`code_fingerprint` covers (for ``pipeline show``)."""
    return sorted(_module_closure(module))
