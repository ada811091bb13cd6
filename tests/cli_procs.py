"""`pipeline` command lines run as real processes, cheaply.

:class:`ForkServer` starts one interpreter that imports the CLI once and forks a fresh child per
command line: each child is a real process running :func:`crossbfm.pipeline.cli.main` with its
own stdout, stderr and exit status, as the console script would, without paying the seconds of
interpreter start-up and imports every time (property tests run dozens of command lines). A child
that lets an exception escape prints the traceback and exits 1, as ``python -m`` would.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

TESTS_DIR = Path(__file__).parent

_SERVER = r"""
import json, os, sys, traceback
from crossbfm.pipeline import cli

cli.app  # the typer app, imported once here rather than in every child

for line in sys.stdin:
    request = json.loads(line)
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            for fd, path in ((1, request["stdout"]), (2, request["stderr"])):
                os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
            os.chdir(request["cwd"])
            try:
                cli.main(request["args"])
                code = 0
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except BaseException:
                traceback.print_exc()
                code = 1
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code)
    _, status = os.waitpid(pid, 0)
    print(json.dumps({"rc": os.waitstatus_to_exitcode(status)}), flush=True)
"""


def cli_env(pythonpath: Path = TESTS_DIR) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(pythonpath), env.get("PYTHONPATH", "")])
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[name] = "1"  # no math-library thread pools in the forking parent
    return env


@dataclass(frozen=True)
class Result:
    args: tuple[str, ...]
    returncode: int
    stdout: str
    stderr: str

    def __str__(self) -> str:
        return (
            f"pipeline {' '.join(self.args)} -> exit {self.returncode}\nstdout:\n{self.stdout}\nstderr:\n{self.stderr}"
        )


class ForkServer:
    """One pre-imported CLI interpreter; :meth:`run` forks a child per command line."""

    def __init__(self, workdir: Path):
        self.workdir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        self._count = 0
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _SERVER],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=cli_env(),
            cwd=workdir,
            text=True,
        )

    def run(self, *args: str, cwd: Path | None = None) -> Result:
        self._count += 1
        out, err = self.workdir / f"{self._count}.out", self.workdir / f"{self._count}.err"
        request = {"args": list(args), "stdout": str(out), "stderr": str(err), "cwd": str(cwd or self.workdir)}
        self._proc.stdin.write(json.dumps(request) + "\n")
        self._proc.stdin.flush()
        reply = self._proc.stdout.readline()
        if not reply:
            raise RuntimeError(f"the fork server died (exit {self._proc.poll()})")
        return Result(tuple(args), json.loads(reply)["rc"], out.read_text(), err.read_text())

    def close(self) -> None:
        self._proc.stdin.close()
        self._proc.wait(timeout=30)
