"""Data-parallel training under torchrun (gloo on CPU), encoder and flow: W processes with batch B
follow one process with batch W x B, and the checkpoint resumes under another world size."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from crossbfm.distributed import DataParallel, process_group_backend

SCRIPT = Path(__file__).with_name("ddp_training.py")
REPO = SCRIPT.parents[1]


def _train(model: str, run_dir: Path, processes: int, batch: int, epochs: int) -> dict:
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}"]
    cmd = (launcher if processes > 1 else [sys.executable]) + [str(SCRIPT), model, str(run_dir)]
    cmd += ["--batch", str(batch), "--epochs", str(epochs)]
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads((run_dir / "history.json").read_text())


@pytest.mark.slow  # four interpreters importing torch each (about 25 s of CPU; 100 s on the loaded 2-core machine)
@pytest.mark.parametrize("model", ["encoder", "flow"])
def test_two_gloo_processes_follow_one_process_with_the_doubled_batch_and_resume_under_one(tmp_path, model):
    single = _train(model, tmp_path / "single", 1, batch=8, epochs=6)
    pair = _train(model, tmp_path / "pair", 2, batch=4, epochs=3)
    assert pair["resumed_from"] == 0
    np.testing.assert_allclose(pair["losses"], single["losses"][:3], rtol=1e-5)
    np.testing.assert_allclose(pair["held_out"], single["held_out"][:3], rtol=1e-5)
    assert single["losses"][-1] < single["losses"][0]  # it learns: the curve is not flat
    # the 2-process checkpoint (global batch 8) resumes in one process with batch 8
    resumed = _train(model, tmp_path / "pair", 1, batch=8, epochs=6)
    assert resumed["resumed_from"] == 3
    np.testing.assert_allclose(resumed["losses"], single["losses"][3:], rtol=1e-5)
    np.testing.assert_allclose(resumed["held_out"], single["held_out"][3:], rtol=1e-5)


def test_shares_of_a_global_batch_cover_it_once_in_order():
    for items in (0, 1, 7, 8):
        parts = [DataParallel(rank, 3).share(items) for rank in range(3)]
        assert [i for part in parts for i in range(items)[part]] == list(range(items))
        assert max(p.stop - p.start for p in parts) - min(p.stop - p.start for p in parts) <= 1


def test_the_process_group_backend_is_nccl_on_cuda_and_gloo_on_the_cpu():
    # a device object needs no GPU; NCCL itself is not exercised here (no GPU on the test machine)
    assert process_group_backend(torch.device("cuda", 1)) == "nccl"
    assert process_group_backend(torch.device("cpu")) == "gloo"
