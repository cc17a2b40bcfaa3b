"""Training steps with every large block from the heap (``M_MMAP_MAX`` 0) against blocks above
32 MB mmapped afresh, alternated in separate processes: step time and peak resident memory.

``mvfan.engine.memory.retain_freed_memory`` raises glibc's mmap threshold to its 32 MB maximum and
turns mmap off for the main heap; this measures what the second part buys and costs:

    python benchmarks/bench_heap.py --config astyx_mvfan --precision bf16 \\
        --data-root ../shared/datasets/astyx_hires2019 --rounds 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

WORKER = r"""
import ctypes, json, resource, statistics, sys, time, torch
from mvfan.engine.memory import retain_freed_memory
retain_freed_memory()
if sys.argv[1] == "mmap":  # blocks above the 32 MB threshold mmapped again (glibc's M_MMAP_MAX default)
    ctypes.CDLL("libc.so.6").mallopt(-4, 65536)
from mvfan.config import load_config
from mvfan.data.build import build_dataset
from mvfan.data.collate import collate
from mvfan.engine.kernels import apply_plan, choose_plan
from mvfan.engine.precision import autocast
from mvfan.model import build_model
config, precision, steps, batch, root, split = sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), sys.argv[6], sys.argv[7]
cfg = load_config(config)
ds = build_dataset(cfg, split, train=True, root=root)
batches = [collate([ds[(i * batch + j) % len(ds)] for j in range(batch)]) for i in range(6)]
torch.manual_seed(0)
model, device = build_model(cfg).train(), torch.device("cpu")
apply_plan(model, choose_plan(model, device, precision, "auto"))
opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
def step(b):
    with autocast(precision, device):
        out = model(b.points)
    loss = model.loss(out, b)
    opt.zero_grad(set_to_none=True)
    loss.total.backward()
    opt.step()
times = []
for i in range(steps + 2):
    t = time.perf_counter()
    step(batches[i % len(batches)])
    times.append(time.perf_counter() - t)
print(json.dumps({"median_s": statistics.median(times[2:]), "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="astyx_pointpillars")
    ap.add_argument("--precision", default="bf16", help="fp32 or bf16 (default bf16)")
    ap.add_argument("--steps", type=int, default=6, help="timed steps per process, after 2 untimed (default 6)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--data-root", default="../shared/datasets/astyx_hires2019")
    ap.add_argument("--split", default="dev_train")
    args = ap.parse_args()
    out = {"mmap": [], "heap": []}
    for r in range(args.rounds):
        for mode in (("mmap", "heap") if r % 2 == 0 else ("heap", "mmap")):
            cmd = [sys.executable, "-c", WORKER, mode, args.config, args.precision, str(args.steps), str(args.batch_size),
                   args.data_root, args.split]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                print(done.stderr[-2000:], file=sys.stderr)
                return 1
            rec = json.loads(done.stdout.strip().splitlines()[-1])
            out[mode].append(rec)
            print(f"round {r + 1} {mode}: {rec['median_s'] * 1000:.0f} ms/step, peak RSS {rec['peak_mb']:.0f} MB", flush=True)
    med = {m: statistics.median(x["median_s"] for x in v) for m, v in out.items()}
    peak = {m: statistics.median(x["peak_mb"] for x in v) for m, v in out.items()}
    print(f"{args.config}, {args.precision}, batch {args.batch_size}: heap / mmap step time {med['heap'] / med['mmap']:.2f}, "
          f"peak memory {peak['heap'] / peak['mmap']:.2f} (medians over {args.rounds} rounds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
