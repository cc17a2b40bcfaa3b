"""Training-step throughput of two settings compared in one process.

Times optimizer steps (forward, loss, backward, clip, AdamW) of a config on simulated data (or the
real Astyx frames with --data-root) under two settings, alternating blocks of 5 steps so that
machine noise hits both alike:

* ``--compare deterministic``: torch's deterministic kernels (what `mvfan train` uses on the CPU)
  against the default kernels;
* ``--compare layout``: the 2D networks in channels_last (``MVFAN.use_channels_last``, what
  `mvfan train` uses) against the default layout;
* ``--compare precision``: bf16 autocast against fp32, both channels_last.

    python benchmarks/bench_train.py --config demo --steps 20
    MKL_CBWR=AUTO,STRICT MKL_DYNAMIC=FALSE python benchmarks/bench_train.py --config demo   # as mvfan train runs
    python benchmarks/bench_train.py --config astyx_mvfan --compare layout --precision bf16 --batch-size 2 \
        --data-root ../shared/datasets/astyx_hires2019 --split dev_train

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
from mvfan.engine.memory import retain_freed_memory
from mvfan.engine.precision import autocast
from mvfan.model import build_model
from mvfan.sim import write_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="demo")
    parser.add_argument("--compare", choices=("deterministic", "layout", "precision"), default="deterministic")
    parser.add_argument("--steps", type=int, default=20, help="timed steps per setting (default 20)")
    parser.add_argument("--batch-size", type=int, default=None, help="default: the config's train.batch_size")
    parser.add_argument("--precision", default=None, help="default: the config's train.precision")
    parser.add_argument("--data-root", default=None, help="a real dataset root (default: simulated frames)")
    parser.add_argument("--split", default="train")
    args = parser.parse_args()
    # As `mvfan train` runs: freed memory kept for reuse (MVFAN_MALLOC=default: glibc's defaults).
    retained = retain_freed_memory()

    cfg = load_config(args.config)
    batch_size = args.batch_size or cfg.train.batch_size
    precision = args.precision or cfg.train.precision
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data_root
        if root is None:
            root = str(Path(tmp) / "sim")
            write_dataset(cfg.data.dataset, root, max(60, 2 * batch_size), seed=0, progress=False)
        ds = build_dataset(cfg, args.split, train=True, root=root)
        batches = [collate([ds[(i * batch_size + j) % len(ds)] for j in range(batch_size)]) for i in range(8)]
    device = torch.device("cpu")
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.utils.deterministic.fill_uninitialized_memory = False
    names = {"deterministic": ("deterministic kernels", "default kernels"), "layout": ("channels_last", "default layout"),
             "precision": ("bf16", "fp32")}[args.compare]
    models = {}
    for setting in (True, False):
        torch.manual_seed(0)
        model = build_model(cfg).train()
        if (args.compare != "layout" or setting) and not model.use_channels_last(device):
            print("note: this config's BEV backbone is narrower than 16 channels and keeps the default layout on the CPU")
        models[setting] = (model, torch.optim.AdamW(model.parameters(), lr=1e-4))

    def step(setting: bool, batch) -> None:
        model, opt = models[setting]
        with autocast(("bf16" if setting else "fp32") if args.compare == "precision" else precision, device):
            out = model(batch.points)
        loss = model.loss(out, batch)
        opt.zero_grad(set_to_none=True)
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()

    def apply(setting: bool) -> None:
        if args.compare == "deterministic":
            torch.use_deterministic_algorithms(setting, warn_only=True)
            torch.utils.deterministic.fill_uninitialized_memory = False

    for setting in (True, False):  # warm-up
        apply(setting)
        for b in batches[:2]:
            step(setting, b)
    times = {True: [], False: []}
    for block in range(max(1, args.steps // 5)):
        for setting in ((True, False) if block % 2 == 0 else (False, True)):
            apply(setting)
            for i in range(5):
                t = time.perf_counter()
                step(setting, batches[(block * 5 + i) % len(batches)])
                times[setting].append(time.perf_counter() - t)
    torch.use_deterministic_algorithms(False)
    fps = {k: batch_size / statistics.median(v) for k, v in times.items()}
    shown = "bf16 vs fp32" if args.compare == "precision" else precision
    print(f"config {args.config}, batch {batch_size}, {shown}, {torch.get_num_threads()} threads, "
          f"freed memory {'kept' if retained else 'returned (glibc defaults)'}, "
          f"{len(times[True])} steps per setting (median)")
    for setting, name in zip((True, False), names):
        print(f"  {name + ':':<22} {fps[setting]:6.2f} frames/s ({1000 * statistics.median(times[setting]):.0f} ms/step)")
    print(f"  {names[0]} / {names[1]} throughput: {fps[True] / fps[False]:.3f}")


if __name__ == "__main__":
    main()
