"""Training-step throughput, and what bitwise CPU reproducibility costs.

Times optimizer steps (forward, loss, backward, clip, AdamW) of a config on simulated data, once
with torch's deterministic kernels (what `mvfan train` uses on the CPU) and once without, in the
same process, alternating blocks of steps so that machine noise hits both alike.

    python benchmarks/bench_train.py --config demo --steps 20
    MKL_CBWR=AUTO,STRICT MKL_DYNAMIC=FALSE python benchmarks/bench_train.py --config demo   # as mvfan train runs

Prints frames per second for each setting and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from mvfan.config import load_config
from mvfan.data.build import build_dataset
from mvfan.data.collate import collate
from mvfan.engine.precision import autocast
from mvfan.model import build_model
from mvfan.sim import write_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="demo")
    parser.add_argument("--steps", type=int, default=20, help="timed steps per setting (default 20)")
    parser.add_argument("--batch-size", type=int, default=None, help="default: the config's train.batch_size")
    parser.add_argument("--precision", default=None, help="default: the config's train.precision")
    args = parser.parse_args()

    cfg = load_config(args.config)
    batch_size = args.batch_size or cfg.train.batch_size
    precision = args.precision or cfg.train.precision
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "sim"
        write_dataset(cfg.data.dataset, root, max(60, 2 * batch_size), seed=0, progress=False)
        ds = build_dataset(cfg, "train", train=True, root=str(root))
        batches = [collate([ds[(i * batch_size + j) % len(ds)] for j in range(batch_size)]) for i in range(8)]
    torch.manual_seed(0)
    model = build_model(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    device = torch.device("cpu")

    def step(batch) -> None:
        with autocast(precision, device):
            out = model(batch.points)
        loss = model.loss(out, batch)
        opt.zero_grad(set_to_none=True)
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()

    for b in batches[:3]:  # warm-up
        step(b)
    times = {True: [], False: []}
    for block in range(args.steps // 5):
        for deterministic in ((True, False) if block % 2 == 0 else (False, True)):
            torch.use_deterministic_algorithms(deterministic, warn_only=True)
            torch.utils.deterministic.fill_uninitialized_memory = False
            for i in range(5):
                t = time.perf_counter()
                step(batches[(block * 5 + i) % len(batches)])
                times[deterministic].append(time.perf_counter() - t)
    torch.use_deterministic_algorithms(False)
    fps = {k: batch_size / statistics.median(v) for k, v in times.items()}
    print(f"config {args.config}, batch {batch_size}, {precision}, {torch.get_num_threads()} threads, "
          f"{len(times[True])} steps per setting (median)")
    print(f"  deterministic kernels: {fps[True]:6.2f} frames/s ({1000 * statistics.median(times[True]):.0f} ms/step)")
    print(f"  default kernels:       {fps[False]:6.2f} frames/s ({1000 * statistics.median(times[False]):.0f} ms/step)")
    print(f"  deterministic / default throughput: {fps[True] / fps[False]:.3f}")


if __name__ == "__main__":
    main()
