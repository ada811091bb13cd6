"""The stage engine, exercised through real `pipeline` processes on the toy graph in tests/toy_stages."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

TESTS_DIR = Path(__file__).parent
GRAPH = "toy_stages:STAGES"


def _env(pythonpath: Path = TESTS_DIR) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(pythonpath), env.get("PYTHONPATH", "")])
    return env


def pipeline_cmd(workspace: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "crossbfm.pipeline.cli", *args, "--graph", GRAPH, "-w", str(workspace)]


def run_cli(workspace: Path, *args: str, pythonpath: Path = TESTS_DIR, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run(pipeline_cmd(workspace, *args), env=_env(pythonpath), capture_output=True, text=True, timeout=120)
    if check and result.returncode != 0:
        raise AssertionError(f"exit {result.returncode}\nstdout:\n{result.stdout}\nstderr:\n{result.stderr}")
    return result


def built_and_cached(result: subprocess.CompletedProcess) -> dict[str, str]:
    """{stage: "built" | "cached"} from the run's progress lines."""
    states = {}
    for line in result.stderr.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0] in ("source", "double", "total") and parts[1] in ("built", "cached"):
            states[parts[0]] = parts[1]
    return states


def manifests(workspace: Path) -> dict[str, dict]:
    """Every stage manifest in the store without its "run" section (host, times, durations)."""
    found = {}
    for path in sorted((workspace / "store").glob("*/*/manifest.json")):
        manifest = json.loads(path.read_text())
        manifest.pop("run")
        found[f"{manifest['stage']}/{manifest['key']}"] = manifest
    return found


def test_same_configuration_same_key_in_two_processes(tmp_path):
    code = (
        "from crossbfm.pipeline import open_pipeline;"
        f"p = open_pipeline({str(tmp_path)!r}, graph={GRAPH!r}, overrides={{'double.factor': 3}});"
        "print(p.key('total'))"
    )
    keys = []
    for seed in ("1", "2"):
        env = _env() | {"PYTHONHASHSEED": seed}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        keys.append(out.stdout.strip())
    assert keys[0] == keys[1] and len(keys[0]) == 64


def test_parameter_change_reruns_stage_and_downstream_only(tmp_path):
    first = run_cli(tmp_path, "run")
    assert built_and_cached(first) == {"source": "built", "double": "built", "total": "built"}
    again = run_cli(tmp_path, "run")
    assert built_and_cached(again) == {"source": "cached", "double": "cached", "total": "cached"}

    status = run_cli(tmp_path, "status", "--set", "double.factor=3")
    assert "parameter factor: 2.0 -> 3.0" in status.stdout
    changed = run_cli(tmp_path, "run", "--set", "double.factor=3")
    assert built_and_cached(changed) == {"source": "cached", "double": "built", "total": "built"}
    assert "units 4 built / 0 reused" in changed.stderr


def test_one_changed_unit_reruns_only_that_unit_downstream(tmp_path):
    run_cli(tmp_path, "run")
    changed = run_cli(tmp_path, "run", "--set", "source.item_offsets=['item2=5']")
    lines = {line.split()[0]: line for line in changed.stderr.splitlines() if "built" in line}
    assert "units 1 built / 3 reused" in lines["source"]
    assert "units 1 built / 3 reused" in lines["double"]


def test_code_change_reruns_that_stage(tmp_path):
    package = tmp_path / "code" / "toy_stages"
    shutil.copytree(TESTS_DIR / "toy_stages", package, ignore=shutil.ignore_patterns("__pycache__"))
    workspace = tmp_path / "ws"
    run_cli(workspace, "run", pythonpath=package.parent)

    # a comment does not change the code fingerprint (keys hash the AST) ...
    double = package / "double.py"
    double.write_text(double.read_text() + "\n# a comment\n")
    assert built_and_cached(run_cli(workspace, "run", pythonpath=package.parent))["double"] == "cached"

    # ... a code change does, and re-runs that stage and what reads it, not its upstream
    double.write_text(double.read_text().replace("values * ctx.params.factor", "values * ctx.params.factor + 0.0"))
    status = run_cli(workspace, "status", pythonpath=package.parent)
    assert "code changed" in status.stdout
    after = run_cli(workspace, "run", pythonpath=package.parent)
    assert built_and_cached(after) == {"source": "cached", "double": "built", "total": "built"}


def _wait_for(predicate, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("timed out waiting")
        time.sleep(0.05)


def _published_units(workspace: Path, stage: str) -> list[Path]:
    return list((workspace / "store" / stage / "units").glob("*/unit.json"))


def test_kill_9_mid_stage_then_resume_matches_uninterrupted_run(tmp_path):
    sets = ["--set", "source.n_items=8", "--set", "source.sleep_s=0.4", "-j", "1"]
    killed = tmp_path / "killed"
    proc = subprocess.Popen(pipeline_cmd(killed, "run", *sets), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for(lambda: len(_published_units(killed, "source")) >= 3)
    proc.send_signal(signal.SIGKILL)
    proc.wait()

    # nothing half-published is visible: every unit folder is complete, no stage entry exists yet
    for folder in (killed / "store" / "source" / "units").iterdir():
        assert (folder / "unit.json").is_file(), f"incomplete unit folder {folder}"
    assert not list((killed / "store").glob("*/*/manifest.json"))
    done_before = len(_published_units(killed, "source"))
    assert 3 <= done_before < 8
    # the unit in progress kept its resumable state under its own key (or, killed between publishing
    # a unit and clearing its state, that unit's); every other finished unit left none
    assert len(list((killed / "store" / "source" / "scratch").iterdir())) <= 1

    resumed = run_cli(killed, "run", *sets)
    assert f"units {8 - done_before} built / {done_before} reused" in resumed.stderr
    assert not list((killed / "store" / "source" / "scratch").iterdir())

    clean = tmp_path / "clean"
    run_cli(clean, "run", *sets)
    assert manifests(killed) == manifests(clean)
    assert len(manifests(clean)) == 3


def test_corrupted_output_is_named_by_verify_and_rebuilt_by_run(tmp_path):
    run_cli(tmp_path, "run")
    assert "all outputs match" in run_cli(tmp_path, "verify").stdout
    before = manifests(tmp_path)

    target = next((tmp_path / "store" / "double" / "units").glob("*/values.npy"))
    data = bytearray(target.read_bytes())
    data[-1] ^= 0xFF
    target.write_bytes(bytes(data))

    bad = run_cli(tmp_path, "verify", check=False)
    assert bad.returncode == 4
    assert str(target.relative_to(tmp_path / "store" / "double" / "units").parts[-1]) in bad.stderr
    assert "double/units/" in bad.stderr

    status = run_cli(tmp_path, "status")
    assert "corrupt" in status.stdout
    rebuilt = run_cli(tmp_path, "run")
    assert "units 1 built / 3 reused" in rebuilt.stderr
    assert built_and_cached(rebuilt)["total"] == "cached"  # same content, same downstream key
    assert "all outputs match" in run_cli(tmp_path, "verify").stdout
    assert manifests(tmp_path) == before


def test_second_concurrent_run_gets_the_lock_message(tmp_path):
    slow = ["--set", "source.n_items=6", "--set", "source.sleep_s=0.5", "-j", "1"]
    first = subprocess.Popen(pipeline_cmd(tmp_path, "run", *slow), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for(lambda: len(_published_units(tmp_path, "source")) >= 1)
        second = run_cli(tmp_path, "run", *slow, check=False)
        assert second.returncode == 3
        assert f"locked by pid {first.pid}" in second.stderr
        assert "--wait" in second.stderr
        waited = run_cli(tmp_path, "run", *slow, "--wait")  # queues behind the first, then finds it all cached
        assert built_and_cached(waited) == {"source": "cached", "double": "cached", "total": "cached"}
    finally:
        first.wait(timeout=60)
    assert first.returncode == 0


def test_unknown_configuration_key_fails_with_a_suggestion(tmp_path):
    result = run_cli(tmp_path, "run", "--set", "source.n_itmes=3", check=False)
    assert result.returncode == 2
    assert "unknown parameter source.n_itmes" in result.stderr
    assert "did you mean 'n_items'" in result.stderr

    (tmp_path / "pipeline.toml").write_text("[dobule]\nfactor = 2.0\n")
    result = run_cli(tmp_path, "status", check=False)
    assert result.returncode == 2 and "did you mean 'double'" in result.stderr

    (tmp_path / "pipeline.toml").write_text('[double]\nfactor = "two"\n')
    result = run_cli(tmp_path, "status", check=False)
    assert result.returncode == 2 and "double.factor: expected float" in result.stderr


def test_config_file_and_set_precedence(tmp_path):
    from crossbfm.pipeline import open_pipeline

    (tmp_path / "pipeline.toml").write_text("[double]\nfactor = 5.0\n[source]\nn_items = 2\n")
    pipeline = open_pipeline(tmp_path, graph=GRAPH, overrides={"double.factor": 7})
    assert pipeline.params["double"].factor == 7.0
    assert pipeline.params["source"].n_items == 2


def test_gc_drops_unreferenced_entries(tmp_path):
    run_cli(tmp_path, "run")
    run_cli(tmp_path, "run", "--set", "double.factor=3")
    dry = run_cli(tmp_path, "gc", "--dry-run", "--set", "double.factor=3")
    # the factor-2 double and total entries, their 4 double units and 1 total unit
    assert "would remove 7 store folders" in dry.stdout
    run_cli(tmp_path, "gc", "--set", "double.factor=3")
    again = run_cli(tmp_path, "run", "--set", "double.factor=3")
    assert built_and_cached(again) == {"source": "cached", "double": "cached", "total": "cached"}
    assert len(list((tmp_path / "store" / "double" / "units").iterdir())) == 4


def test_failed_unit_keeps_the_others_and_names_the_unit(tmp_path):
    result = run_cli(tmp_path, "run", "--set", "source.failing_items=['item1']", check=False)
    assert result.returncode == 1
    assert "stage 'source': 1 of 4 units failed" in result.stderr
    assert "[item=item1] InputError: item1: bad input at frame 7" in result.stderr
    assert len(_published_units(tmp_path, "source")) == 3  # the other units are kept ...
    assert not list((tmp_path / "store").glob("*/*/manifest.json"))  # ... and nothing is published whole
    fixed = run_cli(tmp_path, "run")
    assert "units 1 built / 3 reused" in fixed.stderr


def test_planned_stage_refuses_to_run_and_default_run_stops_before_it(tmp_path):
    cmd = [sys.executable, "-m", "crossbfm.pipeline.cli"]
    graph = ["--graph", "toy_stages:WITH_PLANNED", "-w", str(tmp_path)]
    default = subprocess.run([*cmd, "run", *graph], env=_env(), capture_output=True, text=True)
    assert default.returncode == 0, default.stderr
    assert "planned" not in built_and_cached(default)
    refused = subprocess.run([*cmd, "run", "--until", "planned", *graph], env=_env(), capture_output=True, text=True)
    assert refused.returncode == 5
    assert "stage 'planned' is not implemented yet" in refused.stderr
    assert not (tmp_path / "store" / "planned").exists()  # nothing faked


def test_set_values_are_typed_against_the_parameter_annotations():
    from crossbfm.errors import ConfigError
    from crossbfm.pipeline.config import build_params, parse_override
    from crossbfm.stages.encoder import EncoderParams

    _, _, fractions = parse_override("encoder.data_fractions=0.25,0.5")
    assert build_params(EncoderParams, {"data_fractions": fractions}, "encoder").data_fractions == (0.25, 0.5)
    from crossbfm.stages.tracker import TrackerParams

    _, _, envs = parse_override("tracker.num_envs=none")
    assert build_params(TrackerParams, {"num_envs": envs}, "tracker").num_envs is None
    assert build_params(EncoderParams, {"epochs": 3}, "encoder").epochs == 3
    with pytest.raises(ConfigError, match="encoder.epochs: expected int"):
        build_params(EncoderParams, {"epochs": 2.5}, "encoder")
    with pytest.raises(ConfigError, match="encoder.device: 'tpu' is not one of"):
        build_params(EncoderParams, {"device": "tpu"}, "encoder")


def test_code_fingerprints_do_not_depend_on_the_process_hash_seed():
    code = (
        "from crossbfm.pipeline.fingerprint import code_fingerprint, code_modules;"
        "import crossbfm.pipeline.registry as r;"
        "print([(s.name, code_fingerprint(s.__module__), len(code_modules(s.__module__))) for s in r.DEFAULT_STAGES])"
    )
    outputs = set()
    for seed in map(str, range(8)):  # the traversal once depended on set order: seed 6 showed it
        env = _env() | {"PYTHONHASHSEED": seed}
        outputs.add(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout)
    assert len(outputs) == 1
