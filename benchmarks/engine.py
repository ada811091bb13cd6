"""Engine overhead and artifact hashing throughput.

1. No-op ``pipeline run`` on a fully cached workspace (the toy graph of tests/toy_stages, sized like
   a real corpus: ``--units`` clips x 2 stages + a reduction), as wall time of the whole process,
   against the peer ``python -c pass`` (interpreter start-up) measured in the same run.
   Target: under 1 s beyond Python start-up. Also in-process: the per-output check a run makes
   (stat against the cache: size, mtime, ctime, inode) over every published output, against the
   full re-hash ``verify`` makes. With ``--workspace``, the same on a built default workspace.
2. sha256 of a large file through the store's hasher, against coreutils ``sha256sum``.
   Target: >= 1 GB/s.

Measured (issue 13) on the shared 2-core machine under load (sha256sum at ~120 MB/s, so CPU-bound
figures are inflated several times), no-op ``run --until encoder`` on the default workspace,
interleaved runs: 2.36 s before (code fingerprints re-parsed every module: ~1 s), 1.18 s after
(AST cache; the per-output check of its 225 outputs 31 ms, the full re-hash of 113 MB 0.54 s).
What remains is mostly importing the CLI (~0.6 s, numpy ~0.23 s of it).

Then (no-op ``run --until encoder`` on a default workspace, load average below 1, 2 cores): 1.31 s
wall before, 1.07-1.22 s after planning stopped importing numpy, torch, mujoco, rich and
``importlib.metadata`` (lazy package namespaces, versions from dist-info names, robot-model digests
reused by stat), with Python start-up at 0.05-0.07 s: +1.0-1.15 s, so the < 1 s target is still
missed. In process: importing the CLI 0.31 s, typer's argument parsing 0.33 s (typer 0.29 coerces
values through pydantic, which it imports then), the engine's keys and per-output checks 0.11-0.19 s.

    python benchmarks/engine.py [--units 256] [--hash-mb 1024] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from crossbfm.pipeline.fingerprint import sha256_file  # noqa: E402


def _timed(cmd: list[str], env: dict[str, str], repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(cmd, env=env, check=True, capture_output=True)
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def bench_checks(pipeline, stages: list[str], repeats: int) -> dict[str, float]:
    """Seconds for the cheap per-output check of every published output of ``stages`` (what a run
    and ``status`` do) and for the full re-hash (``verify``), with the number of outputs."""
    entries = [pipeline.entry(name) for name in stages]
    assert all(entries), "every stage must be built"
    outputs = sum(len(e.manifest["outputs"]) + sum(len(u["outputs"]) for u in e.manifest["units"]) for e in entries)
    size = sum(o["bytes"] for e in entries for u in e.manifest["units"] for o in u["outputs"])
    check = min(_time(lambda: [pipeline.damaged_outputs(e) for e in entries]) for _ in range(repeats))
    rehash = min(_time(lambda: [pipeline.damaged_outputs(e, rehash=True) for e in entries]) for _ in range(2))
    return {"outputs": outputs, "output_mb": size / 1e6, "check_s": check, "rehash_s": rehash}


def bench_noop(units: int, repeats: int) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "tests"))
    with tempfile.TemporaryDirectory() as tmp:
        toy = ["--graph", "toy_stages:STAGES", "--set", f"source.n_items={units}", "--set", "source.length=100"]
        cmd = [sys.executable, "-m", "crossbfm.pipeline.cli", "run", *toy, "-w", tmp, "-q"]
        subprocess.run(cmd + ["-j", "2"], env=env, check=True, capture_output=True)
        noop_s = _timed(cmd, env, repeats)
        python_s = _timed([sys.executable, "-c", "pass"], env, repeats)
        import_s = _timed([sys.executable, "-c", "import crossbfm.pipeline.cli"], env, repeats)
        sys.path.insert(0, str(ROOT / "tests"))
        from crossbfm.pipeline import open_pipeline

        overrides = {"source.n_items": units, "source.length": 100}
        checks = bench_checks(
            open_pipeline(tmp, graph="toy_stages:STAGES", overrides=overrides), ["source", "double", "total"], repeats
        )
    return {
        "units": units * 2 + 1,
        "noop_run_s": noop_s,
        "python_startup_s": python_s,
        "cli_import_s": import_s,
        "overhead_beyond_startup_s": noop_s - python_s,
        **{f"toy_{k}": v for k, v in checks.items()},
    }


def bench_noop_real(workspace: Path, repeats: int) -> dict[str, float]:
    """No-op ``pipeline run --until encoder`` on a real workspace the caller built (all cached)."""
    from crossbfm.pipeline import open_pipeline

    cmd = [sys.executable, "-m", "crossbfm.pipeline.cli", "run", "--until", "encoder", "-w", str(workspace), "-q"]
    env = dict(os.environ)
    subprocess.run(cmd, env=env, check=True, capture_output=True)  # must already be fresh: this is cheap
    pipeline = open_pipeline(workspace)
    stages = pipeline.graph.upstream("encoder") + ["encoder"]
    checks = bench_checks(pipeline, stages, repeats)
    return {"real_noop_run_s": _timed(cmd, env, repeats), **{f"real_{k}": v for k, v in checks.items()}}


def bench_hash(megabytes: int, repeats: int) -> dict[str, float]:
    with tempfile.NamedTemporaryFile(dir=ROOT, prefix=".hashbench-") as f:
        block = os.urandom(1 << 20)
        for _ in range(megabytes):
            f.write(block)
        f.flush()
        path = Path(f.name)
        sha256_file(path)  # warm the page cache
        ours = min(_time(lambda: sha256_file(path)) for _ in range(repeats))
        peer = min(
            _time(lambda: subprocess.run(["sha256sum", str(path)], check=True, capture_output=True))
            for _ in range(repeats)
        )
    size_mb = megabytes * (1 << 20) / 1e6
    return {"file_mb": size_mb, "ours_mb_s": size_mb / ours, "sha256sum_mb_s": size_mb / peer}


def _check_row(prefix: str, noop: dict[str, float]) -> tuple[str, str, str, str, str]:
    outputs, size = noop[f"{prefix}_outputs"], noop[f"{prefix}_output_mb"]
    check, rehash = noop[f"{prefix}_check_s"], noop[f"{prefix}_rehash_s"]
    return (
        f"  per-output check, {outputs} outputs",
        f"{check * 1e3:.0f} ms",
        f"re-hash {size:.0f} MB {rehash * 1e3:.0f} ms",
        f"x{rehash / check:.1f}",
        "part of the no-op run",
    )


def _time(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--units", type=int, default=256, help="items in the toy source stage")
    parser.add_argument("--hash-mb", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--workspace", type=Path, help="also time a no-op run on this built default workspace")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    noop = bench_noop(args.units, args.repeats)
    hashing = bench_hash(args.hash_mb, max(2, args.repeats // 2))
    if args.workspace:
        noop.update(bench_noop_real(args.workspace, args.repeats))
    rows = [
        (
            "no-op run, cached",
            f"{noop['noop_run_s']:.3f} s",
            f"python -c pass {noop['python_startup_s']:.3f} s",
            f"+{noop['overhead_beyond_startup_s']:.3f} s",
            "< 1 s beyond start-up",
        ),
        ("  (import crossbfm.pipeline.cli)", f"{noop['cli_import_s']:.3f} s", "", "", ""),
        _check_row("toy", noop),
    ]
    if "real_noop_run_s" in noop:
        rows.append(
            (
                "no-op run, default workspace",
                f"{noop['real_noop_run_s']:.3f} s",
                f"python -c pass {noop['python_startup_s']:.3f} s",
                f"+{noop['real_noop_run_s'] - noop['python_startup_s']:.3f} s",
                "< 1 s beyond start-up",
            )
        )
        rows.append(_check_row("real", noop))
    rows += [
        (
            "sha256 throughput",
            f"{hashing['ours_mb_s']:.0f} MB/s",
            f"sha256sum {hashing['sha256sum_mb_s']:.0f} MB/s",
            f"x{hashing['ours_mb_s'] / hashing['sha256sum_mb_s']:.2f}",
            ">= 1000 MB/s",
        ),
    ]
    print(f"engine benchmark ({noop['units']} cached units, {hashing['file_mb']:.0f} MB file)")
    print(f"{'measure':<34}{'crossbfm':>14}  {'peer':<28}{'ratio/delta':>12}  target")
    for name, ours, peer, ratio, target in rows:
        print(f"{name:<34}{ours:>14}  {peer:<28}{ratio:>12}  {target}")
    if args.json:
        args.json.write_text(json.dumps({"noop": noop, "hash": hashing}, indent=1))


if __name__ == "__main__":
    main()
