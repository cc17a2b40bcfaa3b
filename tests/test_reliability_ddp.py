"""With data parallelism every rank skips a step that is non-finite on any of them."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from mvfan.sim import write_dataset

from support.engine_helpers import PROJECT

WORKER = PROJECT / "tests" / "support" / "reliability_ddp_worker.py"


@pytest.mark.skipif(not torch.distributed.is_available() or not torch.distributed.is_gloo_available(),
                    reason="this torch build has no gloo backend")
def test_a_loss_that_is_non_finite_on_one_rank_is_skipped_on_all(tmp_path):
    root = tmp_path / "data"
    write_dataset("vod", root, 16, seed=2, progress=False, val_fraction=0.25)  # 12 train frames
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_CBWR": "AUTO,STRICT"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(WORKER),
                           str(root), str(out)], cwd=PROJECT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert [json.loads((out / f"rank{r}.json").read_text())["skipped_steps"] for r in (0, 1)] == [1, 1]
    rank0, rank1 = (torch.load(out / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert rank0.keys() == rank1.keys() and all(torch.equal(rank0[k], rank1[k]) for k in rank0)  # rank 0 did not step alone
    assert "step 2: non-finite" in proc.stderr
