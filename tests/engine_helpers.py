"""What the engine tests share: a tiny MVFAN and the command lines that train it on simulated VoD data."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Optional

PROJECT = Path(__file__).resolve().parents[1]

# MVFAN with every part on, shrunk so that a training step takes a fraction of a second.
TINY = [
    "data.point_range_m=[0,-12.8,-3,25.6,12.8,2]", "grid.cylinder_range=[0,0,-3,36.2,pi,2]",
    "grid.cylinder_cell=[36.2,pi/320,0.2]", "grid.bev_cell_m=[0.32,0.32,5]", "model.view_channels=8", "model.pfn_channels=8",
    "model.pm_channels=8", "model.knn_k=8", "model.backbone_filters=[8,16,32]", "model.backbone_upsample_filters=[16,16,16]",
    "model.backbone_layer_nums=[1,1,1]", "train.batch_size=4", "train.num_workers=0", "train.log_every_steps=1",
    "train.precise_bn_batches=2",
]


def set_args(overrides: List[str]) -> List[str]:
    return [arg for o in overrides for arg in ("--set", o)]


def mvfan_cmd(*args: str) -> List[str]:
    return [sys.executable, "-m", "mvfan", *args]


def run_mvfan(*args: str, env: Optional[Dict[str, str]] = None, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the command line in a fresh process (what a user types), from the project folder."""
    full_env = {**os.environ, **(env or {})}
    proc = subprocess.run(mvfan_cmd(*args), cwd=PROJECT, env=full_env, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"mvfan {' '.join(args)} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return proc
