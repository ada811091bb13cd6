"""The Ray executor on a real local cluster (``ray start --head`` on loopback, 2 CPUs, in its own
process group): the same store as the local pool, a worker killed mid-unit retried, two drivers
racing on one store, and run settings from ``pipeline.toml``.

The cluster is started once for the module (seconds); each driver is a real ``pipeline`` process
joining it with ``--ray-address``. Token authentication uses a token made for this module.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
from test_engine import GRAPH, TESTS_DIR, _published_units, _wait_for
from test_pipeline_default import _manifests as default_manifests

from crossbfm.errors import ConfigError
from crossbfm.pipeline import open_pipeline
from crossbfm.pipeline.config import RunSettings, run_settings
from crossbfm.pipeline.executor import UnitTask, execute_unit, stage_path
from crossbfm.pipeline.stage import StageContext, UnitSpec
from crossbfm.pipeline.store import Store

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'crossbfm[ray]')")
REPO = TESTS_DIR.parent
# the key under which cluster_env carries the head's host:port for _ray_cmd (read by no program)
HEAD_ADDRESS = "TEST_RAY_HEAD_ADDRESS"
SLOW = ["--set", "source.n_items=6", "--set", "source.sleep_s=1.5"]


def _free_port() -> int:
    with socket.socket() as sock:  # the OS picks from its ephemeral range, outside Ray's worker ports
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def cluster_env():
    """Environment of a running 2-CPU head node; drivers join it with ``--ray-address``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(TESTS_DIR), env.get("PYTHONPATH", "")])
    env.update({"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32), "OMP_NUM_THREADS": "1"})
    temp_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    address = f"127.0.0.1:{_free_port()}"
    ray_cli = str(Path(sys.executable).with_name("ray"))
    head = subprocess.Popen(
        [ray_cli, "start", "--head", "--block", "--num-cpus", "2", "--port", address.split(":")[1]]
        + ["--node-ip-address", "127.0.0.1", "--include-dashboard", "false", "--disable-usage-stats"]
        + ["--temp-dir", temp_dir],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # the head and every process it starts share one group, ended below
    )
    try:
        for line in head.stdout:
            if "Ray runtime started" in line:
                break
        else:
            raise AssertionError("ray start --head exited before the cluster started")
        threading.Thread(target=head.stdout.read, daemon=True).start()  # keep its pipe drained
        yield {**env, HEAD_ADDRESS: address}
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(head.pid, signal.SIGKILL)  # what SIGTERM left of the group (raylet, GCS)
        except ProcessLookupError:
            pass
        head.wait()
        shutil.rmtree(temp_dir, ignore_errors=True)


def _ray_cmd(env: dict[str, str], workspace: Path, *args: str, graph: str | None = GRAPH) -> list[str]:
    cmd = [sys.executable, "-m", "crossbfm.pipeline.cli", *args, "-w", str(workspace)]
    cmd += ["--executor", "ray", "--ray-address", env[HEAD_ADDRESS]]
    return cmd + (["--graph", graph] if graph else [])


def _run(env, workspace, *args, graph=GRAPH, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run(
        _ray_cmd(env, workspace, *args, graph=graph), env=env, capture_output=True, text=True, timeout=timeout
    )


def _start_run(env, workspace: Path, *args: str, stdout=subprocess.PIPE) -> subprocess.Popen:
    """A ``pipeline run`` driver on the cluster, running in the background; stderr (text) piped."""
    return subprocess.Popen(
        _ray_cmd(env, workspace, "run", *args), env=env, stdout=stdout, stderr=subprocess.PIPE, text=True
    )


def _verify(env, workspace, graph=GRAPH) -> None:
    cmd = [sys.executable, "-m", "crossbfm.pipeline.cli", "verify", "-w", str(workspace)] + (
        ["--graph", graph] if graph else []
    )
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and "all outputs match" in result.stdout, result.stdout + result.stderr


@pytest.mark.slow  # the cluster's start-up and a driver's workers: about a minute on 2 loaded cores
def test_worker_killed_mid_unit_is_retried_and_the_run_completes(cluster_env, tmp_path):
    proc = _start_run(cluster_env, tmp_path, *SLOW)
    # a running unit's temp folder is store/tmp/unit-<key>-<worker pid>-<uuid>
    found: list[tuple[str, int]] = []

    def running_unit() -> bool:
        for path in (tmp_path / "store" / "tmp").glob("unit-*"):
            match = re.fullmatch(r"unit-([0-9a-f]{16})-(\d+)-[0-9a-f]{12}", path.name)
            if match:
                found.append((match[1], int(match[2])))
                return True
        return False

    _wait_for(running_unit, timeout_s=120)
    key_prefix, pid = found[0]
    os.kill(pid, signal.SIGKILL)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    assert "source    built" in err and "units 6 built / 0 reused" in err, err
    units = _published_units(tmp_path, "source")
    assert len(units) == 6
    (killed_unit,) = [u for u in units if u.parent.name.startswith(key_prefix)]
    assert json.loads(killed_unit.read_text())["run"]["pid"] != pid  # published by the retry, in another worker
    _verify(cluster_env, tmp_path)


@pytest.mark.slow
def test_two_drivers_racing_on_one_store_get_the_lock_message_and_nothing_corrupt(cluster_env, tmp_path):
    # units long enough that the first driver still holds the lock when the second has imported
    long_units = ["--set", "source.n_items=4", "--set", "source.sleep_s=10"]
    first = _start_run(cluster_env, tmp_path, *long_units, stdout=subprocess.DEVNULL)
    try:
        _wait_for(lambda: f'"pid": {first.pid}' in _read(tmp_path / "lock"), timeout_s=120)  # holds the lock
        second = _run(cluster_env, tmp_path, "run", *long_units)
        assert second.returncode == 3, second.stderr
        assert f"locked by pid {first.pid}" in second.stderr and "--wait" in second.stderr
    finally:
        _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err[-3000:]
    _verify(cluster_env, tmp_path)
    assert len(_published_units(tmp_path, "source")) == 4


def _read(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        return ""


RAY_ABORT = "You have likely discovered a bug in Ray"
"""What Ray 2.60's driver prints when its task manager aborts the process while tasks are being
cancelled (a C++ check, "Tried to complete task that was not pending"): not the toolkit's handling."""


def _interrupt_a_run(cluster_env, workspace: Path) -> tuple[subprocess.Popen, str]:
    proc = _start_run(cluster_env, workspace, *SLOW)
    _wait_for(lambda: len(_published_units(workspace, "source")) >= 1, timeout_s=120)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    return proc, err


@pytest.mark.slow
def test_ctrl_c_cancels_the_outstanding_tasks_and_exits_130(cluster_env, tmp_path):
    for attempt in range(3):  # a run Ray itself aborted says nothing of ours: try a fresh workspace
        workspace = tmp_path / f"attempt{attempt}"
        proc, err = _interrupt_a_run(cluster_env, workspace)
        if proc.returncode == 130 or RAY_ABORT not in err:
            break
    assert proc.returncode == 130 and "interrupted" in err, err[-3000:]
    done = len(_published_units(workspace, "source"))
    assert done < 6
    time.sleep(2 * 1.5)  # longer than a unit: a task left running would publish meanwhile
    assert len(_published_units(workspace, "source")) == done
    _verify(cluster_env, workspace)


def test_two_attempts_finishing_the_same_unit_publish_it_once(tmp_path):
    """What happens when a retry races a slow node: the first rename wins, the other is dropped."""
    from toy_stages.source import SourceParams, SourceStage

    params = SourceParams(sleep_s=0.3)
    spec = UnitSpec("item1", fingerprint={"offset": 0.0, "fails": False})
    task = UnitTask(stage_path(SourceStage), StageContext(params, {}, tmp_path), spec, "ab" * 32, tmp_path)
    outcomes: list = []
    threads = [threading.Thread(target=lambda: outcomes.append(execute_unit(task))) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert [o.error for o in outcomes] == [None, None]
    assert outcomes[0].record == outcomes[1].record  # both report the winner's record
    store = Store(tmp_path)
    assert store.unit_keys("source") == [task.key]
    assert sorted(p.name for p in store.unit_dir("source", task.key).iterdir()) == [
        ".stat.json",
        "unit.json",
        "values.npy",
    ]
    assert not list(store.tmp.glob("unit-*")), "the loser's temp folder is dropped"


def test_run_settings_come_from_the_file_and_the_command_line_wins(tmp_path):
    config = tmp_path / "pipeline.toml"
    config.write_text('executor = "ray"\nray_address = "10.0.0.1:6379"\n\n[source]\nn_items = 2\n')
    assert run_settings(config) == RunSettings(executor="ray", ray_address="10.0.0.1:6379")
    assert run_settings(config, ray_address="127.0.0.1:7000").ray_address == "127.0.0.1:7000"
    assert open_pipeline(tmp_path, config, graph=GRAPH).params["source"].n_items == 2  # the tables still apply
    config.write_text('executor = "dask"\n')
    with pytest.raises(ConfigError, match=r"pipeline.toml: executor: 'dask' is not one of 'local', 'ray'"):
        run_settings(config)
    config.write_text('ray_address = "10.0.0.1:6379"\n')
    with pytest.raises(ConfigError, match="ray_address is set but the executor is 'local'"):
        run_settings(config)
    with pytest.raises(ConfigError, match="--executor/--ray-address: ray_address is set"):
        run_settings(None, executor="local", ray_address="10.0.0.1:6379")


DEFAULT_UP_TO_ALIGN = [
    "--until", "align", "-j", "2",
    "--set", "ingest.duration_s=30", "--set", "ingest.clips_per_behaviour=1",
    "--set", "ingest.clips=walk*,run*", "--set", "retarget.robots=g1,t1",
]  # fmt: skip


@pytest.mark.slow  # two runs of the real stages (about a minute each on 2 loaded cores)
def test_default_pipeline_up_to_align_gives_the_local_pool_store_byte_for_byte(cluster_env, tmp_path):
    env = {k: v for k, v in cluster_env.items() if k != "CROSSBFM_ROBOT_PATH"}  # the embedded default only
    local = subprocess.run(
        [sys.executable, "-m", "crossbfm.pipeline.cli", "run", *DEFAULT_UP_TO_ALIGN, "-w", str(tmp_path / "local")],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert local.returncode == 0, local.stderr[-3000:]
    distributed = _run(env, tmp_path / "ray", "run", *DEFAULT_UP_TO_ALIGN, graph=None, timeout=600)
    assert distributed.returncode == 0, distributed.stderr[-3000:]
    # keys, parameters, every output's sha256 and metrics
    assert default_manifests(tmp_path / "ray") == default_manifests(tmp_path / "local")
    stores = [
        sorted(p.relative_to(w) for p in (w / "store").glob("*/units/*"))
        for w in (tmp_path / "local", tmp_path / "ray")
    ]
    assert stores[0] == stores[1] and stores[0]
    _verify(env, tmp_path / "ray", graph=None)
