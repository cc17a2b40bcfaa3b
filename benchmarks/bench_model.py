"""Parameter counts and forward latency per frame of every model variant (the model issue).

Inputs: simulated VoD single-scan frames (camera-view filter and range crop as in training) and
Astyx frames (the real release that $MVFAN_ASTYX_ROOT names, else simulated).
Batch 1, eval mode, no gradients; fp32 and bf16 autocast. Latency is the forward pass alone
(pillarization to head outputs), median over the timed frames after warm-up; decoding and NMS are
timed separately (issue "speed" measures end to end).

    python benchmarks/bench_model.py [--frames 8] [--warmup 2] [--variants vod_mvfan,astyx_mvfan]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from mvfan.config import load_config
from mvfan.data.collate import collate
from mvfan.datasets.build import build_dataset
from mvfan.model import build_model
from mvfan.sim import write_dataset

VOD = ["vod_pointpillars", "vod_pp_mv", "vod_pp_mv_nopm", "vod_pp_fa", "vod_mvfan_nopm", "vod_mvfan"]
ASTYX = ["astyx_pointpillars", "astyx_mvfan"]
# The real release from $MVFAN_ASTYX_ROOT (e.g. ../shared/datasets/astyx_hires2019), else simulated frames.
REAL_ASTYX = Path(os.environ["MVFAN_ASTYX_ROOT"]) if os.environ.get("MVFAN_ASTYX_ROOT") else None


def frames_for(name: str, roots: dict, n: int):
    cfg = load_config(name)
    fmt = cfg.data.dataset
    split = "dev_val" if fmt == "astyx" and roots["astyx_real"] else "train"
    ds = build_dataset(cfg, split, train=False, root=str(roots[fmt]))
    return cfg, [collate([ds[i]]) for i in range(min(n, len(ds)))]


def time_variant(name: str, roots: dict, frames: int, warmup: int, precision: str):
    torch.manual_seed(0)
    cfg, batches = frames_for(name, roots, frames + warmup)
    model = build_model(cfg).eval()
    fwd, dec = [], []
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if precision == "bf16" else torch.no_grad
    with torch.no_grad():
        for i, batch in enumerate(batches):
            with ctx():
                t0 = time.perf_counter()
                out = model(batch.points)
                t1 = time.perf_counter()
                model.decode(out, batch.frame_ids)
                t2 = time.perf_counter()
            if i >= warmup:
                fwd.append(t1 - t0)
                dec.append(t2 - t1)
    points = statistics.mean(b.points.num_points for b in batches)
    params = sum(p.numel() for p in model.parameters())
    return params, statistics.median(fwd) * 1e3, statistics.median(dec) * 1e3, points


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8, help="timed frames per variant and precision")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--variants", default=",".join(VOD + ASTYX))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        real = REAL_ASTYX is not None and REAL_ASTYX.is_dir()
        roots = {"vod": Path(tmp) / "vod", "astyx": REAL_ASTYX if real else Path(tmp) / "astyx", "astyx_real": real}
        write_dataset("vod", roots["vod"], args.frames + args.warmup + 4, seed=0, progress=False)
        if not roots["astyx_real"]:
            roots["astyx"] = Path(tmp) / "astyx"
            write_dataset("astyx", roots["astyx"], args.frames + args.warmup + 4, seed=0, progress=False)
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; Astyx inputs: "
              f"{'real dev_val frames' if roots['astyx_real'] else 'simulated'}; batch 1, eval, median of {args.frames} frames")
        print(f"{'variant':<20}{'params':>11}{'points':>8}{'fp32 fwd ms':>13}{'bf16 fwd ms':>13}{'decode ms':>11}")
        for name in args.variants.split(","):
            params, fp32, dec, points = time_variant(name, roots, args.frames, args.warmup, "fp32")
            _, bf16, _, _ = time_variant(name, roots, args.frames, args.warmup, "bf16")
            print(f"{name:<20}{params:>11,}{points:>8.0f}{fp32:>13.1f}{bf16:>13.1f}{dec:>11.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
