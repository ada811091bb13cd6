"""The content-addressed store inside a workspace, atomic publishing, and the workspace lock.

Layout (``<workspace>`` defaults to ``./.crossbfm``)::

    <workspace>/pipeline.toml              optional configuration
    <workspace>/lock                        held (flock) by the run that writes; names its holder
    <workspace>/store/<stage>/<key>/        a published stage entry: manifest.json + stage-level files
    <workspace>/store/<stage>/units/<key>/  a published unit: unit.json + the files it wrote
    <workspace>/store/<stage>/scratch/<key>/ a running unit's resumable state (removed once published)
    <workspace>/store/<stage>/latest.json   components of the last entry built (for `status` reasons)
    <workspace>/store/<stage>/staged/       a forced rebuild (`run --force`) not switched in yet:
                                            staged/<key>/ (entry), staged/units/<key>/ (units)
    <workspace>/store/tmp/                  work in progress; never read, cleared by the next run
    <workspace>/last_run.json               the resolved configuration of the last `run` (`--last`)
    <workspace>/code_cache.json             AST digests of source files (speeds up code fingerprints)
    <workspace>/file_cache.json             digests of robot models and their meshes by stat (speeds up keys)

A folder is published by writing everything into ``store/tmp/…``, fsyncing the files and the
record (``unit.json`` / ``manifest.json``, written last), then renaming the folder into place.
Rename is atomic, so a crash at any point leaves either nothing or a complete entry.

A forced rebuild publishes into ``staged/`` while the old folders stay in place and valid; once
the whole stage is built it switches each folder in (:meth:`Store.switch_in`: old folder renamed
aside, new one renamed into place, old one deleted), units first and the entry last. A crash
between those two renames is repaired by :meth:`Store.recover` at the start of the next run.

Each published folder also keeps ``.stat.json`` (size, mtime, ctime and inode per file), a cache
that lets a run detect a modified output without re-hashing everything: any write to a file
changes its ctime, even when the writer restores the mtime. ``verify`` re-hashes regardless.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import time
import uuid
from collections.abc import Iterator, Mapping
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from crossbfm.errors import LockHeldError
from crossbfm.pipeline.fingerprint import sha256_file, stat_signature
from crossbfm.pipeline.records import check_latest, check_manifest, check_unit, read_record
from crossbfm.pipeline.stage import StageEntry

DEFAULT_WORKSPACE = Path(".crossbfm")
MANIFEST_NAME = "manifest.json"
UNIT_RECORD_NAME = "unit.json"
STAT_CACHE_NAME = ".stat.json"
LAST_RUN_NAME = "last_run.json"
CODE_CACHE_NAME = "code_cache.json"
FILE_CACHE_NAME = "file_cache.json"
STAGED = "staged"
_OLD_SUFFIX = ".old"
_RECORD_NAMES = frozenset({MANIFEST_NAME, UNIT_RECORD_NAME, STAT_CACHE_NAME})


def write_json_atomic(path: Path, value: Any, fsync: bool = True) -> None:
    """Write JSON via a temp file, fsync and rename (the file is either old or new, never partial).
    ``fsync=False`` for caches: after a crash they may be old, never partial."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(value, f, indent=1, sort_keys=True, allow_nan=False)
        f.write("\n")
        f.flush()
        if fsync:
            os.fsync(f.fileno())
    os.replace(tmp, path)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def hash_outputs(folder: Path) -> list[dict[str, Any]]:
    """``[{"path", "sha256", "bytes"}]`` for every file under ``folder`` except store records, sorted."""
    outputs = []
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        rel = path.relative_to(folder).as_posix()
        if rel in _RECORD_NAMES:
            continue
        outputs.append({"path": rel, "sha256": sha256_file(path), "bytes": path.stat().st_size})
    return outputs


def _stat_snapshot(folder: Path, outputs: list[Mapping[str, Any]]) -> dict[str, list[int]]:
    return {out["path"]: stat_signature((folder / out["path"]).stat()) for out in outputs}


def check_outputs(folder: Path, outputs: list[Mapping[str, Any]], rehash: bool = False) -> list[str]:
    """Relative paths of outputs that are missing or whose content changed.

    Without ``rehash``, files whose size, mtime, ctime and inode match the stat cache are
    trusted; others are re-hashed (and the cache refreshed when they still match).
    """
    cache_path = folder / STAT_CACHE_NAME
    try:
        stored = json.loads(cache_path.read_text())
    except (OSError, ValueError):
        stored = {}
    if not isinstance(stored, dict):
        stored = {}
    cache = {} if rehash else dict(stored)
    bad = []
    for out in outputs:
        path = folder / out["path"]
        try:
            st = path.stat()
        except (FileNotFoundError, NotADirectoryError):
            bad.append(out["path"])
            continue
        stat_key = stat_signature(st)
        if cache.get(out["path"]) == stat_key:
            continue
        if not path.is_file() or st.st_size != out["bytes"] or sha256_file(path) != out["sha256"]:
            bad.append(out["path"])
            continue
        cache[out["path"]] = stat_key
    if not bad and any(stored.get(path) != value for path, value in cache.items()):
        try:
            write_json_atomic(cache_path, {**stored, **cache}, fsync=False)
        except OSError:
            pass  # a read-only store still verifies; the cache is only an optimisation
    return bad


@dataclass(frozen=True)
class Store:
    """Paths and publishing inside one workspace."""

    workspace: Path

    @property
    def root(self) -> Path:
        return self.workspace / "store"

    @property
    def tmp(self) -> Path:
        return self.root / "tmp"

    def entry_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def unit_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / "units" / key

    def scratch_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / "scratch" / key

    def latest_path(self, stage: str) -> Path:
        return self.root / stage / "latest.json"

    def staged_entry_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / STAGED / key

    def staged_unit_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / STAGED / "units" / key

    @property
    def last_run_path(self) -> Path:
        return self.workspace / LAST_RUN_NAME

    def new_tmp_dir(self, label: str) -> Path:
        self.tmp.mkdir(parents=True, exist_ok=True)
        path = self.tmp / f"{label}-{os.getpid()}-{uuid.uuid4().hex[:12]}"
        path.mkdir()
        return path

    def clear_tmp(self) -> None:
        if self.tmp.exists():
            shutil.rmtree(self.tmp, ignore_errors=True)

    def publish(self, tmp_dir: Path, final_dir: Path, record_name: str, record: Mapping[str, Any]) -> bool:
        """Write the record last, fsync, rename ``tmp_dir`` to ``final_dir``.

        Returns False (and discards ``tmp_dir``) when an identical key was published meanwhile
        by another process; content is keyed, so the existing folder is equally valid.
        """
        for path in tmp_dir.rglob("*"):
            if path.is_file():
                with open(path, "rb") as f:
                    os.fsync(f.fileno())
        write_json_atomic(tmp_dir / record_name, record)
        _fsync_dir(tmp_dir)
        final_dir.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(tmp_dir, final_dir)
        except OSError as exc:
            if exc.errno in (errno.ENOTEMPTY, errno.EEXIST):
                shutil.rmtree(tmp_dir, ignore_errors=True)
                return False
            raise
        _fsync_dir(final_dir.parent)
        snapshot = _stat_snapshot(final_dir, list(record.get("outputs", [])))
        write_json_atomic(final_dir / STAT_CACHE_NAME, snapshot, fsync=False)  # a cache: may be lost, never partial
        return True

    def discard(self, folder: Path) -> None:
        """Remove a published folder: rename it away first so it never looks half-deleted."""
        if not folder.exists():
            return
        self.tmp.mkdir(parents=True, exist_ok=True)
        trash = self.tmp / f"discard-{uuid.uuid4().hex}"
        os.rename(folder, trash)
        shutil.rmtree(trash, ignore_errors=True)

    def switch_in(self, staged_dir: Path, final_dir: Path) -> None:
        """Replace ``final_dir`` by the published ``staged_dir``: the old folder is renamed aside
        (``staged_dir`` + ``.old``), the new one renamed into place, then the old one deleted.
        Each folder is complete at every moment; :meth:`recover` finishes a switch a crash cut."""
        aside = staged_dir.with_name(staged_dir.name + _OLD_SUFFIX)
        final_dir.parent.mkdir(parents=True, exist_ok=True)
        if final_dir.exists():
            self.discard(aside)
            os.rename(final_dir, aside)
        os.rename(staged_dir, final_dir)
        _fsync_dir(final_dir.parent)
        self.discard(aside)

    def recover(self) -> list[Path]:
        """Finish switches a crash interrupted (a folder renamed aside, its replacement not yet in
        place): move the staged folder in, or put the old one back. Returns the folders repaired."""
        repaired = []
        for stage in self.stages_on_disk():
            staged = self.root / stage / STAGED
            if not staged.is_dir():
                continue
            for aside in sorted([*staged.glob(f"*{_OLD_SUFFIX}"), *staged.glob(f"units/*{_OLD_SUFFIX}")]):
                key = aside.name.removesuffix(_OLD_SUFFIX)
                in_units = aside.parent.name == "units"
                final = self.unit_dir(stage, key) if in_units else self.entry_dir(stage, key)
                if not final.exists():
                    replacement = aside.with_name(key)
                    os.rename(replacement if replacement.is_dir() else aside, final)
                    repaired.append(final)
                self.discard(aside)
        return repaired

    def read_entry(self, stage: str, key: str) -> StageEntry | None:
        """The published entry, ``None`` if absent; :class:`DamagedRecordError` if its manifest is damaged."""
        path = self.entry_dir(stage, key)
        manifest = read_record(path / MANIFEST_NAME, check_manifest, key)
        if manifest is None:
            return None
        return StageEntry(stage=stage, key=key, path=path, store_root=self.root, manifest=manifest)

    def read_unit(self, stage: str, key: str, folder: Path | None = None) -> dict[str, Any] | None:
        """A unit's record (from ``folder``, default its published folder), ``None`` if absent;
        :class:`DamagedRecordError` if damaged."""
        folder = self.unit_dir(stage, key) if folder is None else folder
        return read_record(folder / UNIT_RECORD_NAME, check_unit, key)

    def read_latest(self, stage: str) -> dict[str, Any] | None:
        """``latest.json``, ``None`` if absent; :class:`DamagedRecordError` if damaged."""
        return read_record(self.latest_path(stage), check_latest)

    def write_last_run(self, params: Mapping[str, Mapping[str, Any]]) -> None:
        """Record the resolved parameters of the run starting now (``status --last``)."""
        write_json_atomic(self.last_run_path, {"params": params, "created": utc_now()})

    def read_last_run(self) -> dict[str, dict[str, Any]] | None:
        """``{stage: parameters}`` of the last run; ``None`` when none was recorded or the record is unusable."""
        try:
            record = json.loads(self.last_run_path.read_text())
        except (OSError, ValueError):
            return None
        params = record.get("params") if isinstance(record, dict) else None
        if not isinstance(params, dict) or not all(isinstance(v, dict) for v in params.values()):
            return None
        return params

    def stages_on_disk(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and p.name != "tmp")

    def entry_keys(self, stage: str) -> list[str]:
        folder = self.root / stage
        if not folder.exists():
            return []
        return sorted(p.name for p in folder.iterdir() if p.is_dir() and p.name not in ("units", "scratch", STAGED))

    def staged_folders(self, stage: str) -> list[Path]:
        """Everything under ``staged/`` (a forced rebuild that did not finish)."""
        staged = self.root / stage / STAGED
        if not staged.is_dir():
            return []
        units = staged / "units"
        found = [p for p in staged.iterdir() if p.name != "units"]
        return sorted(found + (list(units.iterdir()) if units.is_dir() else []))

    def scratch_keys(self, stage: str) -> list[str]:
        folder = self.root / stage / "scratch"
        return sorted(p.name for p in folder.iterdir()) if folder.exists() else []

    def unit_keys(self, stage: str) -> list[str]:
        folder = self.root / stage / "units"
        return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


def host_info() -> dict[str, Any]:
    """This process: the host name (``socket.gethostname()``'s, without importing socket) and pid."""
    return {"host": os.uname().nodename, "pid": os.getpid()}


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


@contextmanager
def workspace_lock(workspace: Path, command: str, wait: bool, poll_s: float = 0.5) -> Iterator[None]:
    """Hold the workspace's write lock (flock: released by the kernel if the holder dies).

    With ``wait`` the caller blocks until the holder finishes; otherwise :class:`LockHeldError`
    names the holder (pid, host, command, start time).
    """
    workspace.mkdir(parents=True, exist_ok=True)
    path = workspace / "lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        announced = False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                holder = _read_holder(path)
                if not wait:
                    raise LockHeldError(
                        f"workspace {workspace} is locked by {holder}; wait for it to finish or pass --wait"
                    ) from None
                if not announced:
                    print(f"waiting for the workspace lock held by {holder} ...", flush=True)
                    announced = True
                time.sleep(poll_s)
        info = {**host_info(), "command": command, "since": utc_now()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        yield
    finally:
        os.close(fd)  # closing releases the flock


@contextmanager
def try_workspace_lock(workspace: Path, command: str) -> Iterator[bool]:
    """The workspace lock if it is free right now (yields True), else nothing (yields False);
    for read-mostly commands that repair the store only when no run is writing it."""
    with ExitStack() as stack:
        try:
            stack.enter_context(workspace_lock(workspace, command, wait=False))
        except LockHeldError:
            yield False
            return
        yield True


def _read_holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return "another process"
    return f"pid {info.get('pid')} on {info.get('host')} ({info.get('command')!r} since {info.get('since')})"
