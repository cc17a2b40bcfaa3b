"""What the engine tests share: a tiny MVFAN and the command lines that train it on simulated VoD data."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

PROJECT = Path(__file__).resolve().parents[2]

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


# --------------------------------------------------------------------------- processes of the signal tests


class Launched:
    """A command line started in a session of its own (its process group holds it and its workers, nothing else).

    Output goes to files (no pipe can fill up); ``signal_group`` sends a signal the way a terminal's
    Ctrl-C does, to every process of the group; ``members`` lists the group's live processes.
    """

    def __init__(self, args: List[str], work: Path, env: Optional[Dict[str, str]] = None, name: str = "cmd") -> None:
        self.out_path, self.err_path = work / f"{name}.stdout", work / f"{name}.stderr"
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            self.proc = subprocess.Popen(mvfan_cmd(*args), cwd=PROJECT, env={**os.environ, **(env or {})}, stdout=out,
                                         stderr=err, text=True, start_new_session=True, preexec_fn=_default_signals)
        self.pgid = self.proc.pid

    def signal_group(self, signum: int) -> None:
        os.killpg(self.pgid, signum)

    def members(self) -> List[int]:
        return group_members(self.pgid)

    def wait(self, timeout: float = 180) -> int:
        return self.proc.wait(timeout=timeout)

    @property
    def stdout(self) -> str:
        return self.out_path.read_text()

    @property
    def stderr(self) -> str:
        return self.err_path.read_text()

    def wait_until(self, condition, what: str, timeout: float = 180, poll: float = 0.01) -> None:
        """Poll ``condition()`` until true; fail if the process ends first or the time runs out."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"the process ended (exit {self.proc.returncode}) before {what}:\n{self.stdout}\n{self.stderr}")
            time.sleep(poll)
        raise AssertionError(f"no {what} within {timeout} s")

    def no_orphans_within(self, seconds: float = 10.0) -> float:
        """Seconds until every process of the group has ended (fails after ``seconds``)."""
        start = time.monotonic()
        while self.members():
            if time.monotonic() - start > seconds:
                raise AssertionError(f"processes of the group still alive {seconds} s after the command: "
                                     f"{[_cmdline(pid) for pid in self.members()]}")
            time.sleep(0.05)
        return time.monotonic() - start


def _default_signals() -> None:
    """In the child before exec: SIGINT and SIGTERM as a terminal leaves them (the tests may run in a background
    job, whose SIGINT is ignored and would stay ignored until mvfan installs its handlers)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)


def group_members(pgid: int) -> List[int]:
    """The live (not zombie) processes of process group ``pgid`` (Linux /proc)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # state ppid pgrp ...
        if int(fields[2]) == pgid and fields[0] not in ("Z", "X"):
            found.append(int(entry))
    return found


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:200]
    except OSError:
        return f"{pid} (gone)"


def tiny_checkpoint(path: Path, data_root: Path, seed: int = 0) -> Path:
    """A model-only checkpoint of the tiny MVFAN with random weights (inference does not care) and ``data.root``."""
    import torch

    from mvfan.config import config_to_dict, load_config
    from mvfan.engine.checkpoint import save_checkpoint
    from mvfan.model import build_model

    cfg = load_config("vod_mvfan", TINY + [f"data.root={data_root}"])
    torch.manual_seed(seed)
    return save_checkpoint(path, {"config": config_to_dict(cfg), "model": build_model(cfg).state_dict()})


def randomise_bn(module, seed: int = 0):
    """Random running statistics and affine parameters in every BatchNorm of ``module`` (seeded), so
    that a fold or an export that mishandles one shows; returns the module."""
    import torch
    from torch import nn

    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            n = m.num_features
            m.running_mean.copy_(torch.rand(n, generator=g) - 0.5)
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            m.bias.data.copy_(torch.rand(n, generator=g) - 0.5)
    return module
