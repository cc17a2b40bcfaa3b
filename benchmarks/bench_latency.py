"""Inference latency per frame (the speed issue): `mvfan bench` over every input, model and
precision, then the scaling run, printed as the Markdown tables of benchmarks/RESULTS.md.

    python benchmarks/bench_latency.py --astyx-root DIR [--frames 30] [--warmup 5] [--precisions fp32,bf16] [--reference] [--json-out FILE]

(``--astyx-root`` or the environment variable ``MVFAN_ASTYX_ROOT``: the Astyx release.)

Each configuration runs in its own process, the models of one input in alternating blocks of
frames (see mvfan/bench.py); the MVFAN / PointPillars ratios come from the same run, and the
tables name the machine and the precision.
"""

from __future__ import annotations

import argparse
import json
import sys

import torch

from mvfan.bench import PRECISIONS, BenchOptions, format_results, ratios, result_tables, run_bench, split_names
from mvfan.engine.machine import MachineInfo


def markdown(results, scaling) -> str:
    lines = [f"Machine: {MachineInfo(**results['machine']).line()}.", "",
             "| input | model | precision | points | median ms | p90 ms | FPS | peak MB | stages (median ms) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, models in result_tables(results).items():
        for model, precisions in models.items():
            for precision, f in precisions.items():
                stages = ", ".join(f"{k} {v:.1f}" for k, v in f["stages_ms"].items())
                lines.append(f"| {name} | {model} | {precision} | {f['points_mean']:.0f} | {f['median_ms']:.1f} | {f['p90_ms']:.1f} | "
                             f"{1e3 / f['median_ms']:.1f} | {f['peak_mem_mb']:.0f} | {stages} |")
    lines += ["", "MVFAN / PointPillars median latency, same run: " + "; ".join(
        f"{n} {p}: {v:.2f}x" for n, per in ratios(results).items() for p, v in per.items())]
    lines += ["", "| points | model | precision | median ms | peak MB | positional_map ms | radar_backbone ms |", "|---|---|---|---|---|---|---|"]
    for n, models in scaling["scaling"].items():
        for model, precisions in models.items():
            for precision, f in precisions.items():
                st = f["stages_ms"]
                lines.append(f"| {n} | {model} | {precision} | {f['median_ms']:.1f} | {f['peak_mem_mb']:.0f} | "
                             f"{st.get('positional_map', 0):.1f} | {st.get('radar_backbone', 0):.1f} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--scaling-frames", type=int, default=3)
    ap.add_argument("--precisions", default="fp32,bf16", help="comma-separated precisions (default fp32,bf16; auto: the machine's)")
    ap.add_argument("--reference", action="store_true", help="time the plain model instead of the optimised path")
    ap.add_argument("--json-out", help="also write all figures to this JSON file")
    ap.add_argument("--astyx-root", help="the Astyx HiRes2019 release (default: $MVFAN_ASTYX_ROOT)")
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads", flush=True)
    precisions = split_names(args.precisions, PRECISIONS, "precisions")
    results = run_bench(BenchOptions(frames=args.frames, warmup=args.warmup, reference=args.reference, precisions=precisions,
                                     astyx_root=args.astyx_root))
    print(format_results(results), flush=True)
    scaling = run_bench(BenchOptions(frames=args.scaling_frames, warmup=1, reference=args.reference, scaling=True,
                                     precisions=precisions, astyx_root=args.astyx_root))
    print(format_results(scaling), flush=True)
    print()
    print(markdown(results, scaling))
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump({"latency": results, **scaling}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
