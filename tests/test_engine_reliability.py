"""Crash safety and damaged stores, through real `pipeline` processes on the toy graph (tests/toy_stages):
Ctrl-C, kill -9 during --force, garbage in each kind of store record, edits that keep size and mtime."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time

import pytest
from cli_procs import ForkServer
from test_engine import _env, _published_units, _wait_for, built_and_cached, manifests, pipeline_cmd, run_cli

GRAPH = "toy_stages:STAGES"
SLOW = ["--set", "source.n_items=6", "--set", "source.sleep_s=0.3"]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    server = ForkServer(tmp_path_factory.mktemp("cli"))
    yield server
    server.close()


def cli(server: ForkServer, workspace, *args: str, graph: str = GRAPH):
    return server.run(*args, "--graph", graph, "-w", str(workspace))


def _verify_clean(server, workspace) -> None:
    result = cli(server, workspace, "verify")
    assert result.returncode == 0 and "all outputs match" in result.stdout, result


def test_ctrl_c_exits_130_keeps_published_units_and_the_rerun_resumes(tmp_path):
    # Ctrl-C signals the whole process group: the main process and its worker processes
    proc = subprocess.Popen(
        pipeline_cmd(tmp_path, "run", *SLOW, "-j", "2"),
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    _wait_for(lambda: len(_published_units(tmp_path, "source")) >= 2)
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in out + err, err
    done = len(_published_units(tmp_path, "source"))
    assert 2 <= done < 6
    assert "all outputs match" in run_cli(tmp_path, "verify").stdout
    resumed = run_cli(tmp_path, "run", *SLOW, "-j", "1")
    assert f"units {6 - done} built / {done} reused" in resumed.stderr


def test_stopping_the_pool_leaves_no_worker_or_manager_thread_for_the_exit_hook_to_race():
    # Python < 3.12 wakes a still-running manager thread at exit without a lock; after a stop
    # nothing of the pool may still run (an exited manager has closed its pipe, the hook skips it)
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from crossbfm.pipeline.executor import _stop_workers

    pool = ProcessPoolExecutor(2, mp_context=get_context("spawn"))
    futures = [pool.submit(time.sleep, 30) for _ in range(4)]
    _wait_for(lambda: len(pool._processes) == 2 and any(f.running() for f in futures))
    processes = list(pool._processes.values())
    manager = pool._executor_manager_thread
    _stop_workers(pool)
    assert not any(process.is_alive() for process in processes)
    assert not manager.is_alive()


def test_kill_9_during_force_keeps_the_old_outputs_and_the_rerun_finishes(tmp_path):
    run_cli(tmp_path, "run", *SLOW, "-j", "1")
    before = manifests(tmp_path)
    forced = [*SLOW, "-j", "1", "--force", "source"]
    proc = subprocess.Popen(pipeline_cmd(tmp_path, "run", *forced), env=_env(), stderr=subprocess.DEVNULL)
    staged = tmp_path / "store" / "source" / "staged" / "units"
    _wait_for(lambda: len(list(staged.glob("*/unit.json"))) >= 2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()

    # the old entry and every old unit are intact and still the current state
    assert "all outputs match" in run_cli(tmp_path, "verify").stdout
    assert manifests(tmp_path) == before
    assert "stale" not in run_cli(tmp_path, "status", *SLOW).stdout
    assert len(_published_units(tmp_path, "source")) == 6
    rebuilt = len(list(staged.glob("*/unit.json")))
    assert 2 <= rebuilt < 6

    # the same command finishes the forced rebuild, keeping what it had rebuilt, and switches it in
    again = run_cli(tmp_path, "run", *forced)
    assert f"units {6 - rebuilt} built / {rebuilt} reused" in again.stderr
    assert built_and_cached(again) == {"source": "built", "double": "cached", "total": "cached"}
    assert not [p for p in staged.parent.rglob("*") if p.is_file()], "nothing left in staging"
    assert "all outputs match" in run_cli(tmp_path, "verify").stdout
    assert manifests(tmp_path) == before  # deterministic units: the same content


def test_a_switch_cut_between_its_two_renames_is_finished(server, tmp_path):
    """kill -9 between "old folder aside" and "new folder in": the next verify (or run) finishes it."""
    from crossbfm.pipeline.store import Store

    assert cli(server, tmp_path, "run", "-j", "1").returncode == 0
    store = Store(tmp_path)
    entry_key = store.entry_keys("double")[0]
    unit_key = store.unit_keys("double")[0]
    for final, staged in ((store.unit_dir("double", unit_key), store.staged_unit_dir("double", unit_key)),
                          (store.entry_dir("double", entry_key), store.staged_entry_dir("double", entry_key))):  # fmt: skip
        staged.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(final, staged)  # the rebuilt folder, published in staging
        os.rename(final, staged.with_name(staged.name + ".old"))  # ... and the old one moved aside
    status = cli(server, tmp_path, "status")
    assert status.returncode == 0, status
    _verify_clean(server, tmp_path)
    assert built_and_cached(cli(server, tmp_path, "run", "-j", "1")) == dict.fromkeys(
        ("source", "double", "total"), "cached"
    )


def _garbage(path):
    path.write_bytes(b"\x00\xffnot json{")


@pytest.mark.parametrize("record", ["manifest.json", "unit.json", "latest.json", "unit.json valid JSON, wrong shape"])
def test_garbage_in_a_store_record_is_reported_then_rebuilt(server, tmp_path, record):
    assert cli(server, tmp_path, "run", "-j", "1").returncode == 0
    # a no-op run: each unit checked out, so the next checks go by stat signatures alone
    assert set(built_and_cached(cli(server, tmp_path, "run")).values()) == {"cached"}
    before = manifests(tmp_path)
    double = tmp_path / "store" / "double"
    if record == "manifest.json":
        target = next(double.glob("*/manifest.json"))
        _garbage(target)
    elif record == "latest.json":
        target = double / "latest.json"
        _garbage(target)
    else:
        target = next(double.glob("units/*/unit.json"))
        if record == "unit.json":
            _garbage(target)
        else:
            target.write_text(json.dumps({"name": "item0", "outputs": "everything"}))

    verify = cli(server, tmp_path, "verify")
    assert verify.returncode == 4, verify
    assert target.name in verify.stderr and "damaged" in verify.stderr and "Traceback" not in verify.stderr, verify
    status = cli(server, tmp_path, "status")
    assert status.returncode == 0, status
    if record != "latest.json":  # the entry is intact; latest.json only explains staleness
        assert "corrupt" in status.stdout and "damaged" in status.stdout, status
    show = cli(server, tmp_path, "show", "double")
    assert show.returncode == 0 and "Traceback" not in show.stderr, show

    rebuilt = cli(server, tmp_path, "run", "-j", "1")
    assert rebuilt.returncode == 0, rebuilt
    if record == "manifest.json":
        assert "units 0 built / 4 reused" in rebuilt.stderr  # the units were intact
    elif record != "latest.json":
        assert "units 1 built / 3 reused" in rebuilt.stderr
    _verify_clean(server, tmp_path)
    assert manifests(tmp_path) == before


def test_an_edit_that_keeps_size_and_mtime_is_still_rebuilt(server, tmp_path):
    assert cli(server, tmp_path, "run", "-j", "1").returncode == 0
    assert set(built_and_cached(cli(server, tmp_path, "run")).values()) == {"cached"}
    target = next((tmp_path / "store" / "double" / "units").glob("*/values.npy"))
    st = target.stat()
    data = bytearray(target.read_bytes())
    data[-1] ^= 0xFF
    target.write_bytes(bytes(data))
    os.utime(target, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert target.stat().st_size == st.st_size and target.stat().st_mtime_ns == st.st_mtime_ns
    assert "corrupt" in cli(server, tmp_path, "status").stdout
    rebuilt = cli(server, tmp_path, "run", "-j", "1")
    assert "units 1 built / 3 reused" in rebuilt.stderr, rebuilt
    _verify_clean(server, tmp_path)


def test_a_cached_check_reads_no_unit_record_until_a_file_changes(tmp_path, monkeypatch):
    """Once a unit has checked out, later checks stat its ``unit.json`` and outputs instead of
    reading its records; a changed file sends it through the full check again."""
    from crossbfm.pipeline import open_pipeline
    from crossbfm.pipeline.store import Store

    open_pipeline(tmp_path, graph=GRAPH).run(jobs=1)
    assert {s.status for s in open_pipeline(tmp_path, graph=GRAPH).status()} == {"fresh"}  # checks out
    reads = []
    read_unit = Store.read_unit
    monkeypatch.setattr(Store, "read_unit", lambda self, *args: reads.append(args) or read_unit(self, *args))
    assert {s.status for s in open_pipeline(tmp_path, graph=GRAPH).status()} == {"fresh"}
    assert reads == []

    target = next((tmp_path / "store" / "double" / "units").glob("*/values.npy"))
    target.write_bytes(target.read_bytes())  # same bytes, a new ctime
    assert {s.status for s in open_pipeline(tmp_path, graph=GRAPH).status()} == {"fresh"}
    assert len(reads) == 1  # that unit's record, then re-hashed: intact
    (target.parent / "unit.json").write_text("{}")
    states = {s.stage: s for s in open_pipeline(tmp_path, graph=GRAPH).status()}
    assert states["double"].status == "corrupt" and "unit.json (damaged" in states["double"].reasons[0]


def test_a_stage_that_is_not_implemented_is_refused_before_any_work(server, tmp_path):
    refused = cli(server, tmp_path, "run", "--until", "planned", graph="toy_stages:WITH_PLANNED")
    assert refused.returncode == 5, refused
    assert "stage 'planned' is not implemented yet" in refused.stderr
    assert "--until total" in refused.stderr and "nothing was run" in refused.stderr
    assert not (tmp_path / "store").exists()


def test_status_and_show_against_the_last_run(server, tmp_path):
    assert cli(server, tmp_path, "run", "-j", "1", "--set", "double.factor=3").returncode == 0
    status = cli(server, tmp_path, "status")
    assert "stale" in status.stdout and "--last" in status.stdout, status
    last = cli(server, tmp_path, "status", "--last")
    assert last.returncode == 0 and "stale" not in last.stdout and last.stdout.count("fresh") == 3, last
    show = cli(server, tmp_path, "show", "double", "--last", "--json")
    assert json.loads(show.stdout)["params"]["factor"] == 3.0


def test_run_summary_prints_every_metric():
    from crossbfm.pipeline.reporting import summarize_metrics

    metrics = {f"m{i}": i for i in range(12)}
    assert summarize_metrics(metrics, limit=None).count("=") == 12
    assert summarize_metrics(metrics, limit=8, stage="retarget").endswith("(+4 more: pipeline show retarget)")


def test_code_keys_are_the_same_through_the_ast_cache_even_a_damaged_one(tmp_path):
    import crossbfm.pipeline.fingerprint as fingerprint
    from crossbfm.pipeline.registry import DEFAULT_STAGES

    modules = [stage.__module__ for stage in DEFAULT_STAGES[:3]]  # ingest, retarget, align
    fingerprint._CLOSURES.clear()
    plain = [fingerprint.code_fingerprint(m) for m in modules]
    cache_file = tmp_path / "code_cache.json"

    def wrong_shapes() -> None:
        data = json.loads(cache_file.read_text())
        cache_file.write_text(json.dumps(data | {"entries": {k: ["0" * 64, "abc"] for k in data["entries"]}}))

    damage = {
        "absent": lambda: None,
        "written by the first": lambda: None,
        "entries of the wrong shape": wrong_shapes,
        "not JSON": lambda: cache_file.write_bytes(b"\x00 garbage"),
    }
    for case, damage_it in damage.items():
        damage_it()
        fingerprint._CLOSURES.clear()
        cache = fingerprint.AstCache(cache_file)
        assert [fingerprint.code_fingerprint(m, cache) for m in modules] == plain, case
        cache.save()
    fingerprint._CLOSURES.clear()
