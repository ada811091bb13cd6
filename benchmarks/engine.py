"""Engine overhead and artifact hashing throughput.

1. No-op ``pipeline run`` on a fully cached workspace (the toy graph of tests/toy_stages, sized like
   a real corpus: ``--units`` clips x 2 stages + a reduction), as wall and CPU seconds of the whole
   process, against the peer ``python -c pass`` (interpreter start-up) in the same interleaved
   rounds, and with ``--baseline`` the same for another checkout (the code before a change).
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
reused by stat), with Python start-up at 0.05-0.07 s: +1.0-1.15 s, so the < 1 s target was still
missed. In process: importing the CLI 0.31 s, typer's argument parsing 0.33 s (typer 0.29 coerces
values through pydantic, which it imports then), the engine's keys and per-output checks 0.11-0.19 s.

Then (issue 13, last item): a cached run imports neither rich (plain lines; the metrics summary
only for built stages) nor multiprocessing (the pool's imports where a pool starts), and the
workspace's file-digest cache (:mod:`crossbfm.pipeline.reuse`) gives each stage's code fingerprint
and each unit that checked out while their files' stat signatures hold, so the per-output check
reads no ``unit.json`` and no per-folder stat cache (``--workspace``'s 139 outputs: ~10 CPU ms
instead of ~60). Measured with ``--baseline`` (main before, interleaved, 5 rounds) on a copy of
the default workspace up to label (ingest, retarget, label: 139 units; encoder was not built yet),
bytecode cached, at load average 10-12 on the 2 shared cores, in CPU seconds (wall is 2-3x that
at this load): no-op ``run --until label`` 1.054 s before, 0.877 s after (x0.83), beyond the 0.088 s
of ``python -c pass``: +0.966 s before, +0.789 s after. What remains, in process (same load):
typer's import 0.10-0.13 s, the stage modules 0.06-0.09 s (their parameter dataclasses), typer's
parsing 0.27-0.34 s of which pydantic's import ~0.15-0.23 s (typer 0.29.4 builds a pydantic
TypeAdapter for every option that is not a flag, ``parser=`` options included, and no setting
avoids it), the engine 0.08 s (0.05 s of it the retarget stage's robot configs, parsed per plan),
the CLI's own modules 0.02-0.03 s. Again at load 5 (5 rounds): +0.995 CPU s before, +0.813 after
(x0.83), wall +1.69 s before, +1.47 s after (wall is still ~1.8x CPU on 2 cores at load 5). The
< 1 s target is met in CPU seconds, by ~0.2 s; wall seconds on an idle machine could not be
measured here (the machine never went below load 4). Without a bytecode cache
(``--no-bytecode-cache``: ``PYTHONDONTWRITEBYTECODE`` as this sandbox sets it, every crossbfm and
pydantic-core module compiled at each start; 3 rounds, load 10-11): +1.126 CPU s before, +0.981
after (x0.88), at the target rather than under it.

Then (issue 13 item 7's target): a plain ``run`` command line (only ``run``'s own options, in
their plain forms) is read without typer (:mod:`crossbfm.pipeline.cli_run`), so a no-op run
imports neither typer nor pydantic nor any feature package's commands; every other command line
still goes through typer. Start-up as printed: ``python -c pass``; the entry point doing nothing
(``import crossbfm.pipeline.cli``) now costs +0.01-0.02 CPU s on top of it (+0.27-0.42 before).
Measured with ``--baseline`` (main before, 7 interleaved rounds, bytecode cached) on a default
workspace built up to encoder with the embedded default reduced (``ingest.duration_s=120``,
``label.fb_steps=50``, a 1-layer encoder of 1 epoch: 27 clips, 217 units, 226 outputs) and the toy
graph of 513 units, at load average 7.9 on the 2 shared cores: no-op ``run --until encoder``
+0.796 CPU s beyond start-up before, +0.333 after (x0.42; whole process x0.47), wall +1.59 s
before, +0.72 s after; toy +0.913 CPU s before, +0.449 after (its test stages import numpy), wall
+1.98 s before, +0.95 s after. Without a bytecode cache (5 rounds, load 9.7): +0.959 CPU s before,
+0.541 after.
What remains: the stage modules and their parameter dataclasses, the retarget stage's robot
configs parsed per plan (both inside the stages' code fingerprints, so changing them re-keys
every workspace), the engine's per-output check (46-62 ms at that load) and the stdlib.

    python benchmarks/engine.py [--units 256] [--hash-mb 1024] [--workspace WS [--until STAGE]]
        [--baseline CHECKOUT] [--no-bytecode-cache] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from crossbfm.pipeline.fingerprint import sha256_file  # noqa: E402

TOY = ["--graph", "toy_stages:STAGES", "--set", "source.length=100"]


def _env(code: Path, pycache: Path | None, extra_path: Path | None = None) -> dict[str, str]:
    """The environment of a timed process running the toolkit of checkout ``code``: with Python's
    bytecode cache in ``pycache`` (as an installed package has it), or none (``None``: every
    module compiled at each start, as under ``PYTHONDONTWRITEBYTECODE`` without ``__pycache__``)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONDONTWRITEBYTECODE", "PYTHONPYCACHEPREFIX")}
    env["PYTHONPATH"] = os.pathsep.join(str(p) for p in (code, extra_path) if p is not None)
    if pycache is None:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
    else:
        env["PYTHONPYCACHEPREFIX"] = str(pycache)
    return env


def _run(cmd: list[str], env: dict[str, str], **kwargs) -> subprocess.CompletedProcess:
    """``cmd`` run from the root folder: ``python -m`` and ``-c`` put the working folder first on
    ``sys.path``, and this checkout's folder there would shadow the ``PYTHONPATH`` of another."""
    return subprocess.run(cmd, env=env, check=True, capture_output=True, cwd="/", **kwargs)


def _process_s(cmd: list[str], env: dict[str, str]) -> tuple[float, float]:
    """(wall s, CPU s = user + system) of one process run to its end."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    _run(cmd, env)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime


def interleaved(commands: dict[str, tuple[list[str], dict[str, str]]], repeats: int) -> dict[str, dict[str, float]]:
    """Each command once per round, ``repeats`` rounds (load from other processes hits all alike);
    per command the median wall and CPU seconds."""
    samples: dict[str, list[tuple[float, float]]] = {name: [] for name in commands}
    for _ in range(repeats):
        for name, (cmd, env) in commands.items():
            samples[name].append(_process_s(cmd, env))
    return {
        name: {"wall_s": statistics.median(w for w, _ in runs), "cpu_s": statistics.median(c for _, c in runs)}
        for name, runs in samples.items()
    }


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


def bench_noop(codes: dict[str, Path], workspace: Path | None, until: str, args) -> dict:
    """No-op runs of each checkout in ``codes`` on the toy graph (a workspace each: their toy
    stages' code differs) and on ``workspace`` (shared: the stages' keys must agree), interleaved
    with ``python -c pass`` and importing the CLI."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        pycache = None if args.no_bytecode_cache else tmp / "pycache"
        python = [sys.executable, "-c", "pass"]
        commands = {"python -c pass": (python, _env(ROOT, pycache))}
        for label, code in codes.items():
            env = _env(code, pycache, code / "tests")
            toy = [*TOY, "--set", f"source.n_items={args.units}", "-w", str(tmp / f"toy-{label}")]
            cli = [sys.executable, "-m", "crossbfm.pipeline.cli", "run", *toy, "-q"]
            _run(cli + ["-j", "2"], env)
            commands[f"{label}: import the CLI"] = ([sys.executable, "-c", "import crossbfm.pipeline.cli"], env)
            commands[f"{label}: no-op run, toy"] = (cli, env)
            if workspace is not None:
                real = [sys.executable, "-m", "crossbfm.pipeline.cli", "run", "--until", until, "-w", str(workspace)]
                out = _run(real, _env(code, pycache), text=True)
                if " built " in out.stderr:
                    raise SystemExit(f"{label}: the workspace was not up to date for it:\n{out.stderr}")
                commands[f"{label}: no-op run --until {until}"] = (real + ["-q"], _env(code, pycache))
        for cmd, env in commands.values():  # warm the page cache and the bytecode cache
            _run(cmd, env)
        timings = interleaved(commands, args.repeats)
        sys.path.insert(0, str(ROOT / "tests"))
        from crossbfm.pipeline import open_pipeline

        toy = open_pipeline(
            tmp / "toy-after", graph="toy_stages:STAGES", overrides={"source.n_items": args.units, "source.length": 100}
        )
        checks = {"toy": bench_checks(toy, ["source", "double", "total"], args.repeats)}
        if workspace is not None:
            real = open_pipeline(workspace)
            checks["workspace"] = bench_checks(real, real.graph.upstream(until) + [until], args.repeats)
    return {
        "toy_units": 2 * args.units + 1,
        "bytecode_cache": pycache is not None,
        "timings": timings,
        "checks": checks,
    }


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


def _time(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _rows(noop: dict, codes: dict[str, Path]) -> list[tuple[str, str, str, str, str]]:
    timings = noop["timings"]
    python = timings["python -c pass"]
    rows = [("python -c pass (start-up)", f"{python['wall_s']:.3f} s", f"CPU {python['cpu_s']:.3f} s", "", "")]
    for name, t in timings.items():
        if name == "python -c pass":
            continue
        label, _, what = name.partition(": ")
        beyond = t["wall_s"] - python["wall_s"]
        vs = ""
        if label == "after" and "before" in codes:
            before = timings[f"before: {what}"]
            vs = f"x{t['cpu_s'] / before['cpu_s']:.2f} CPU of before"
        target = "< 1 s beyond start-up" if what.startswith("no-op") else ""
        rows.append(
            (
                f"{label}: {what}",
                f"{t['wall_s']:.3f} s",
                f"CPU {t['cpu_s']:.3f} s (+{t['cpu_s'] - python['cpu_s']:.3f})",
                f"+{beyond:.3f} s {vs}",
                target,
            )
        )
    for where, c in noop["checks"].items():
        rows.append(
            (
                f"  per-output check, {where}: {c['outputs']} outputs",
                f"{c['check_s'] * 1e3:.0f} ms",
                f"re-hash {c['output_mb']:.0f} MB {c['rehash_s'] * 1e3:.0f} ms",
                f"x{c['rehash_s'] / c['check_s']:.1f}",
                "part of the no-op run",
            )
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--units", type=int, default=256, help="items in the toy source stage")
    parser.add_argument("--hash-mb", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--workspace", type=Path, help="also time a no-op run on this built default workspace")
    parser.add_argument("--until", default="encoder", help="the last stage of the no-op run on --workspace")
    parser.add_argument(
        "--baseline", type=Path, help="a checkout of the code before (its no-op runs interleaved with this one's)"
    )
    parser.add_argument("--no-bytecode-cache", action="store_true", help="every module compiled at each start")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    codes = {"after": ROOT} if args.baseline is None else {"before": args.baseline.resolve(), "after": ROOT}
    noop = bench_noop(codes, args.workspace, args.until, args)
    hashing = bench_hash(args.hash_mb, max(2, args.repeats // 2))
    rows = _rows(noop, codes) + [
        (
            "sha256 throughput",
            f"{hashing['ours_mb_s']:.0f} MB/s",
            f"sha256sum {hashing['sha256sum_mb_s']:.0f} MB/s",
            f"x{hashing['ours_mb_s'] / hashing['sha256sum_mb_s']:.2f}",
            ">= 1000 MB/s",
        ),
    ]
    cache = "bytecode cached" if noop["bytecode_cache"] else "no bytecode cache"
    print(
        f"engine benchmark ({noop['toy_units']} cached toy units, {hashing['file_mb']:.0f} MB file; {cache}; "
        f"medians of {args.repeats} interleaved rounds; load average {' '.join(f'{x:.1f}' for x in os.getloadavg())})"
    )
    if args.baseline is not None:
        print(f"before: {args.baseline}; after: {ROOT}")
    print(
        "start-up = `python -c pass`: the interpreter with site and the editable install's finder; "
        "'import the CLI' is the entry point doing nothing on top of it (`import crossbfm.pipeline.cli`)"
    )
    print(f"{'measure':<44}{'wall':>10}  {'CPU (beyond start-up)':<28}{'wall beyond, ratio':>30}  target")
    for name, wall, cpu, ratio, target in rows:
        print(f"{name:<44}{wall:>10}  {cpu:<28}{ratio:>30}  {target}")
    if args.json:
        args.json.write_text(json.dumps({"noop": noop, "hash": hashing, "load": os.getloadavg()}, indent=1))


if __name__ == "__main__":
    main()
