"""Training-step time of two checkouts of mvfan (say, main before and after a change), alternated.

Each round runs one process per checkout, in turns (the order reversed every round), so that a
noisy machine hits both alike; each process builds the config's model with the code of its
checkout, lays it out as that code's trainer does (its kernel plan, or channels_last for code
older than kernel plans), and times optimizer steps (forward, loss, backward, clip, AdamW) with
deterministic kernels on batches of the real Astyx frames. Prints each process's median and the
medians over the rounds.

    git worktree add /tmp/before 7945794
    python benchmarks/compare_checkouts.py --before /tmp/before --after . --config astyx_pointpillars \\
        --precision bf16 --steps 8 --rounds 3 --data-root ../shared/datasets/astyx_hires2019
    ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 python benchmarks/compare_checkouts.py ...
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

WORKER = r"""
import json, statistics, sys, time, torch
from mvfan.config import load_config
from mvfan.data.build import build_dataset
from mvfan.data.collate import collate
from mvfan.engine.memory import retain_freed_memory
from mvfan.engine.precision import autocast
from mvfan.model import build_model
retain_freed_memory()
config, precision, steps, batch, root, split = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5], sys.argv[6]
cfg = load_config(config)
ds = build_dataset(cfg, split, train=True, root=root)
batches = [collate([ds[(i * batch + j) % len(ds)] for j in range(batch)]) for i in range(6)]
torch.manual_seed(0)
model = build_model(cfg).train()
device = torch.device("cpu")
try:
    from mvfan.engine.kernels import apply_plan, choose_plan
    plan = choose_plan(model, device, precision, "auto")
    apply_plan(model, plan)
    layout = plan.describe()
except ImportError:  # code from before kernel plans: its trainer ran channels_last
    model.use_channels_last(device)
    layout = "channels_last (no kernel plans in this checkout)"
opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
torch.use_deterministic_algorithms(True, warn_only=True)
torch.utils.deterministic.fill_uninitialized_memory = False
def step(b):
    with autocast(precision, device):
        out = model(b.points)
    loss = model.loss(out, b)
    opt.zero_grad(set_to_none=True)
    loss.total.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    opt.step()
for b in batches[:2]:
    step(b)
times = []
for i in range(steps):
    t = time.perf_counter()
    step(batches[i % len(batches)])
    times.append(time.perf_counter() - t)
print(json.dumps({"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "layout": layout}))
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--before", required=True, help="the first checkout (a folder holding mvfan/)")
    parser.add_argument("--after", required=True, help="the second checkout")
    parser.add_argument("--config", default="astyx_pointpillars")
    parser.add_argument("--precision", default="fp32", help="fp32 or bf16 (both checkouts must know it)")
    parser.add_argument("--steps", type=int, default=8, help="timed steps per process (after 2 untimed)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--data-root", default="../shared/datasets/astyx_hires2019")
    parser.add_argument("--split", default="dev_train")
    args = parser.parse_args()
    sides = {"before": Path(args.before).resolve(), "after": Path(args.after).resolve()}
    for name, path in sides.items():
        if not (path / "mvfan" / "__init__.py").is_file():
            parser.error(f"--{name} {path}: no mvfan/ package there")
    medians = {name: [] for name in sides}
    for r in range(args.rounds):
        for name in (("before", "after") if r % 2 == 0 else ("after", "before")):
            env = dict(os.environ, PYTHONPATH=str(sides[name]))
            cmd = [sys.executable, "-c", WORKER, args.config, args.precision, str(args.steps), str(args.batch_size),
                   str(Path(args.data_root).resolve()), args.split]
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd="/")
            if proc.returncode != 0:
                print(proc.stderr[-3000:], file=sys.stderr)
                return 1
            rec = json.loads(proc.stdout.strip().splitlines()[-1])
            medians[name].append(rec["median_s"])
            print(f"round {r + 1} {name}: {rec['median_s'] * 1000:.0f} ms/step ({rec['min_s'] * 1000:.0f}-{rec['max_s'] * 1000:.0f}), "
                  f"{args.batch_size / rec['median_s']:.3f} frames/s; {rec['layout']}", flush=True)
    before, after = statistics.median(medians["before"]), statistics.median(medians["after"])
    print(f"{args.config}, {args.precision}, batch {args.batch_size}: before {args.batch_size / before:.3f} frames/s, "
          f"after {args.batch_size / after:.3f} frames/s, after / before throughput {before / after:.2f} "
          f"(medians over {args.rounds} rounds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
