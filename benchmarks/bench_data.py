"""Data-path benchmark: simulator throughput and loader throughput.

    python benchmarks/bench_data.py [--frames 1000] [--astyx-root ../shared/datasets/astyx_hires2019 | $MVFAN_ASTYX_ROOT]

Prints wall times measured in this run; nothing is compared against stored numbers.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mvfan.datasets.astyx.loader import AstyxDataset
from mvfan.datasets.vod.loader import VodDataset

PROJECT = Path(__file__).resolve().parents[1]


def time_simulate(out: Path, fmt: str, frames: int, scans: int) -> float:
    start = time.perf_counter()
    cmd = [sys.executable, "-m", "mvfan", "simulate", "--format", fmt, "--out", str(out), "--frames", str(frames),
           "--scans", str(scans), "--seed", "0", "--no-progress"]
    subprocess.run(cmd, check=True)
    return time.perf_counter() - start


def time_load(ds) -> float:
    start = time.perf_counter()
    for i in range(len(ds)):
        ds[i]
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--astyx-root", default=os.environ.get("MVFAN_ASTYX_ROOT"),
                        help="a real Astyx release to time loading too (default $MVFAN_ASTYX_ROOT; none: simulated frames only)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, scans, frames in (("vod", 1, args.frames), ("vod", 5, args.frames // 5), ("astyx", 1, args.frames // 5)):
            out = Path(tmp) / f"{fmt}_{scans}"
            seconds = time_simulate(out, fmt, frames, scans)
            print(f"simulate --format {fmt} --scans {scans} --frames {frames}: {seconds:.1f} s wall (process start included)")
            ds = VodDataset(out, "train") if fmt == "vod" else AstyxDataset(out, "train")
            seconds = time_load(ds)
            print(f"  load {len(ds)} simulated frames: {seconds:.2f} s ({1000 * seconds / len(ds):.2f} ms a frame)")
    if args.astyx_root and Path(args.astyx_root, "radar_6455").is_dir():
        ds = AstyxDataset(args.astyx_root, "train")
        seconds = time_load(ds)
        print(f"load {len(ds)} real Astyx frames: {seconds:.2f} s ({1000 * seconds / len(ds):.2f} ms a frame)")


if __name__ == "__main__":
    main()
