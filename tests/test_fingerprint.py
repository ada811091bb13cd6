"""Fingerprint inputs that planning a run reads: library versions, robot-model digests through the
workspace's file-digest cache, and what planning imports."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

from crossbfm.pipeline import fingerprint, reuse
from crossbfm.pipeline.registry import DEFAULT_STAGES
from crossbfm.robots import resolve

HEAVY_MODULES = ("numpy", "torch", "mujoco", "scipy", "mcap", "google.protobuf", "mjlab", "numba")


def test_library_versions_from_folder_names_equal_the_installed_metadata():
    names = sorted({name for stage in DEFAULT_STAGES for name in stage.libraries} | {"pytest", "no-such-dist-xyz"})
    fingerprint._library_version.cache_clear()
    for name in names:
        try:
            expected = metadata.version(name)
        except metadata.PackageNotFoundError:
            expected = "absent"
        assert fingerprint._library_version(name) == expected, name
    # spelling variants of one distribution name are one name (PEP 503)
    assert fingerprint._library_version("Mujoco_Warp") == fingerprint._library_version("mujoco-warp")


def _model(tmp_path: Path) -> tuple[Path, Path]:
    mesh = tmp_path / "assets" / "part.stl"
    mesh.parent.mkdir()
    mesh.write_bytes(b"solid part\nendsolid part\n")
    xml = tmp_path / "robot.xml"
    xml.write_text('<mujoco><compiler meshdir="assets"/><asset><mesh file="part.stl"/></asset></mujoco>')
    return xml, mesh


def test_model_digest_is_reused_while_files_are_unchanged_and_recomputed_after_any_write(tmp_path, monkeypatch):
    xml, mesh = _model(tmp_path)
    cache_file = tmp_path / "file_cache.json"
    computed = []
    hash_files = resolve._hash_model_files
    monkeypatch.setattr(resolve, "_hash_model_files", lambda *args: computed.append(args) or hash_files(*args))

    def digest() -> str:
        cache = fingerprint.FileDigestCache(cache_file)  # a fresh process's view of the workspace
        fingerprint.use_file_digests(cache)
        try:
            return resolve.model_files_sha256(xml)
        finally:
            cache.save()
            fingerprint.use_file_digests(fingerprint.FileDigestCache())

    first = digest()
    assert digest() == first and len(computed) == 1  # second process: from the cache
    assert set(json.loads(cache_file.read_text())["entries"][f"robot model {xml.resolve()}"][1]) == {
        str(xml.resolve()),
        str(mesh.resolve()),
    }

    # the same size and mtime put back: the ctime still tells the mesh was written
    stat = mesh.stat()
    mesh.write_bytes(b"solid PART\nendsolid PART\n")
    os.utime(mesh, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    changed = digest()
    assert changed != first and len(computed) == 2
    assert changed == hash_files(xml.resolve())[0]

    cache_file.write_bytes(b"\x00 not json")  # a damaged cache is an empty one
    assert digest() == changed and len(computed) == 3


def test_planning_a_run_imports_no_numerical_library(tmp_path):
    """`pipeline status` computes every stage's key (code, libraries, robot models) without numpy,
    torch or mujoco: what keeps a no-op run near interpreter start-up."""
    script = (
        "import sys\n"
        "from crossbfm.pipeline import cli\n"
        "try:\n"
        f"    cli.main(['status', '--workspace', {str(tmp_path / 'ws')!r}])\n"
        "except SystemExit as exc:\n"
        "    assert not exc.code, exc.code\n"
        f"print(sorted(m for m in {HEAVY_MODULES!r} if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert "ingest" in out.stdout, out.stdout  # the status table was printed
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout


LINES_GRAPH = """
from crossbfm.pipeline.stage import Stage, UnitSpec


class LinesStage(Stage):
    name = "lines"
    libraries = ()
    description = "one text file per unit"

    def units(self, ctx):
        return [UnitSpec(f"part{i}") for i in range(3)]

    def run_unit(self, ctx, unit, out_dir):
        (out_dir / "text.txt").write_text(unit.name)
        return {}


STAGES = (LinesStage,)
"""
NOT_FOR_A_NO_OP_RUN = (*HEAVY_MODULES, "rich", "multiprocessing", "concurrent.futures", "typer", "pydantic")
"""What a run with every stage cached must not import: a plain ``run`` command line is read
without typer (which would import pydantic to convert every non-flag option's value)."""


def test_a_no_op_run_imports_no_numerical_library_nor_rich_nor_multiprocessing(tmp_path):
    """`pipeline run` with everything cached plans, checks every output and prints plain lines."""
    (tmp_path / "lines_graph.py").write_text(LINES_GRAPH)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    args = ["run", "--graph", "lines_graph:STAGES", "--workspace", str(tmp_path / "ws")]
    build = subprocess.run(
        [sys.executable, "-m", "crossbfm.pipeline.cli", *args, "-j", "1"], env=env, capture_output=True, text=True
    )
    args += ["-j", "2"]  # a pool's worth of jobs: still no pool, nor multiprocessing, for a no-op
    assert build.returncode == 0 and "lines     built" in build.stderr, build.stderr
    script = (
        "import sys\n"
        "from crossbfm.pipeline import cli\n"
        "try:\n"
        f"    cli.main({args!r})\n"
        "except SystemExit as exc:\n"
        "    assert not exc.code, exc.code\n"
        f"print(sorted(m for m in {NOT_FOR_A_NO_OP_RUN!r} if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    assert "lines     cached" in out.stderr, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_a_code_fingerprint_is_reused_while_its_sources_and_their_folders_are_unchanged(tmp_path, monkeypatch):
    package = tmp_path / "extension_stages"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "stage.py").write_text("from extension_stages import helpers\n\nSCALE = helpers.SCALE\n")
    helpers = package / "helpers.py"
    helpers.write_text("SCALE = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "extension_stages", raising=False)
    computed = []
    code_fingerprint = fingerprint.code_fingerprint
    monkeypatch.setattr(fingerprint, "code_fingerprint", lambda *args: computed.append(args) or code_fingerprint(*args))

    def code_key() -> str:  # as a fresh process of the workspace computes it
        fingerprint._CLOSURES.clear()
        fingerprint._module_source.cache_clear()
        cache = reuse.ReuseCache(tmp_path / "file_cache.json")
        try:
            return reuse.code_fingerprint("extension_stages.stage", fingerprint.AstCache(), cache)
        finally:
            cache.save()

    first = code_key()
    assert code_key() == first and len(computed) == 1  # from the cache: no source read

    stat = helpers.stat()  # an imported module edited, size and mtime put back: the ctime tells
    helpers.write_text("SCALE = 2\n")
    os.utime(helpers, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    edited = code_key()
    assert edited != first and len(computed) == 2

    (package / "unused.py").write_text("X = 1\n")  # a module added to the folder: recomputed, same code
    assert code_key() == edited and len(computed) == 3
    assert code_key() == edited and len(computed) == 3


def test_a_code_fingerprint_is_guarded_by_the_file_of_every_module_it_covers():
    """The files whose stat signatures keep a stage's code fingerprint are its modules' own
    (``crossbfm/a/b.py`` or ``crossbfm/a/b/__init__.py``) in the checkout being planned."""
    package_dir = Path(fingerprint.__file__).resolve().parents[1]
    for stage in DEFAULT_STAGES:
        for name in fingerprint.code_modules(stage.__module__):
            parts = name.split(".")[1:]
            module_file = package_dir.joinpath(*parts[:-1], f"{parts[-1]}.py") if parts else None
            assert reuse.source_file(name) in {module_file, package_dir.joinpath(*parts, "__init__.py")}, name


@pytest.mark.parametrize(
    "package",
    ["crossbfm.bfm", "crossbfm.encoder", "crossbfm.flow", "crossbfm.release", "crossbfm.retarget", "crossbfm.robots"],
)
def test_lazy_package_namespaces_export_what_they_list(package):
    module = __import__(package, fromlist=["__all__"])
    for name in module.__all__:
        assert getattr(module, name) is not None, f"{package}.{name}"
