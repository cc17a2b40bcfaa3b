"""Data parallelism: 2 CPU processes (gloo, started by torchrun) against one process on the same data."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mvfan.engine.logging import read_metrics
from mvfan.sim import write_dataset

from support.engine_helpers import PROJECT

WORKER = PROJECT / "tests" / "support" / "ddp_worker.py"
# One thread per process on both sides: BatchNorm statistics over sparse canvases change in the
# last bits with the reduction order, so equal thread counts are what makes the runs comparable.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_CBWR": "AUTO,STRICT"}


def _run(cmd, timeout=300):
    proc = subprocess.run(cmd, cwd=PROJECT, env=ENV, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(map(str, cmd))} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr[-4000:]}"


@pytest.mark.skipif(not torch.distributed.is_available() or not torch.distributed.is_gloo_available(),
                    reason="this torch build has no gloo backend")
@pytest.mark.parametrize("width", ["tiny", "wide"])
def test_two_gloo_ranks_match_one_process_with_micro_batches(tmp_path, width):
    """``wide``: 16-channel networks, which train channels_last (weights and gradients too)."""
    root = tmp_path / "data"
    write_dataset("vod", root, 20, seed=2, progress=False, val_fraction=0.2)  # 16 train frames, 4 val
    ddp, single = tmp_path / "ddp", tmp_path / "single"
    extra = ["wide"] if width == "wide" else []
    _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(WORKER), str(root), str(ddp), "0",
          *extra])
    _run([sys.executable, str(WORKER), str(root), str(single), "2", *extra])  # batch 4 as 2 micro-batches of 2
    assert json.loads((ddp / "world.json").read_text()) == {"world_size": 2, "threads": 1, "channels_last": width == "wide"}

    rank0, rank1 = torch.load(ddp / "rank0.pt", weights_only=True), torch.load(ddp / "rank1.pt", weights_only=True)
    assert all(torch.equal(rank0[k], rank1[k]) for k in rank0)  # parameters and buffers stay identical
    reference = torch.load(single / "rank0.pt", weights_only=True)

    def losses(run: Path):
        return [(r["step"], r["loss"]) for r in read_metrics(run / "run" / "metrics.jsonl") if r["kind"] == "train"]

    got, want = losses(ddp), losses(single)
    assert [s for s, _ in got] == [s for s, _ in want] == [1, 2, 3]
    for (_, a), (_, b) in zip(got, want):
        for key in a:
            assert abs(a[key] - b[key]) <= 1e-5, (key, a[key], b[key])
    for key, value in reference.items():
        if value.is_floating_point():
            assert torch.allclose(rank0[key], value, atol=1e-5, rtol=1e-4), key
    # Validation ran sharded over both ranks and was gathered on rank 0.
    val_ddp, val_single = json.loads((ddp / "val.json").read_text()), json.loads((single / "val.json").read_text())
    assert val_ddp["entire_area"]["mAP"]["3d"]["r11"] == pytest.approx(val_single["entire_area"]["mAP"]["3d"]["r11"], abs=1e-6)
