"""End-to-end latency per frame of a checkpoint under each backend, alternated in one process.

    python benchmarks/deploy_speed.py --checkpoint weights/astyx_mvfan.pt --astyx-root ../shared/datasets/astyx_hires2019

Each backend runs batch-1 inference on the same real frames (``--split``, default dev_val), end to
end: the range crop, the plan (pillars, kNN, FPS) and the graph or network, and decoding with NMS
(reading the files is excluded). The backends take turns in blocks of ``--block`` frames for
``--rounds`` rounds, the order reversed every round, so that a noisy machine slows them alike.
Prints, per backend, the median and p90 latency, its spread (the median of each round's median,
min to max) and the frames per second at the median, beside the machine; ``--json`` writes them.
Until ``mvfan bench`` alternates backends itself (docs/deploy.md), this is the deployment benchmark.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--astyx-root", default=os.environ.get("MVFAN_ASTYX_ROOT"), help="the Astyx release (default $MVFAN_ASTYX_ROOT)")
    p.add_argument("--split", default="dev_val")
    p.add_argument("--frames", type=int, default=8, help="distinct frames, cycled (default 8)")
    p.add_argument("--block", type=int, default=4, help="frames per backend per turn (default 4)")
    p.add_argument("--rounds", type=int, default=5, help="rounds of turns (default 5)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--backends", default="torch-fp32,torch-bf16,onnxruntime-fp32,openvino-fp32,openvino-bf16",
                   help="comma-separated BACKEND-PRECISION (torch, onnxruntime, openvino; fp32, bf16; openvino-int8 with --int8)")
    p.add_argument("--int8", help="an INT8 model of the checkpoint (`mvfan export CKPT OUT.xml --int8`), timed as openvino-int8")
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    if not args.astyx_root:
        p.error("give --astyx-root or set MVFAN_ASTYX_ROOT")
    torch.set_num_threads(args.threads)

    from mvfan.data.collate import collate
    from mvfan.datasets.build import build_dataset
    from mvfan.deploy.export import onnx_bytes
    from mvfan.deploy.runtime import ExportedModel
    from mvfan.engine.checkpoint import load_model
    from mvfan.engine.fast_inference import optimize_for_inference
    from mvfan.engine.machine import describe
    from mvfan.engine.precision import autocast

    model, cfg, _ = load_model(args.checkpoint, "cpu")
    dataset = build_dataset(cfg, args.split, train=False, root=args.astyx_root)
    batches = [collate([dataset[i]]) for i in range(min(args.frames, len(dataset)))]
    data = None
    runners = {}
    for spec in args.backends.split(","):
        backend, precision = spec.rsplit("-", 1)
        if backend == "torch":
            net = optimize_for_inference(model, precision, device=torch.device("cpu"))

            def run(batch, net=net, precision=precision):
                with torch.no_grad(), autocast(precision, torch.device("cpu")):
                    return net.decode(net(batch.points), batch.frame_ids)
        elif precision == "int8":
            if not args.int8:
                p.error("openvino-int8: give --int8 OUT.xml, written by `mvfan export CKPT OUT.xml --int8`")
            float_precision = "bf16" if describe(torch.device("cpu")).native_bf16 else "fp32"
            exported = ExportedModel.load(args.int8, "openvino", threads=args.threads, precision=float_precision)
            if not exported.int8:
                p.error(f"--int8 {args.int8}: not an INT8 model (no mvfan.precision = int8 in its metadata)")

            def run(batch, exported=exported):
                with torch.no_grad():
                    return exported.decode(exported(batch.points), batch.frame_ids)
        else:
            if data is None:
                data, _ = onnx_bytes(model, cfg, source=args.checkpoint, check=False)
            exported = ExportedModel.from_bytes(data, backend, threads=args.threads, precision=precision)

            def run(batch, exported=exported):
                with torch.no_grad():
                    return exported.decode(exported(batch.points), batch.frame_ids)
        runners[spec] = run
    for run in runners.values():  # warm-up: kernels chosen, caches filled
        for batch in batches[:2]:
            run(batch)
    times = {spec: [] for spec in runners}
    rounds = {spec: [] for spec in runners}
    order = list(runners)
    k = 0
    for r in range(args.rounds):
        for spec in (order if r % 2 == 0 else order[::-1]):
            mine = []
            for _ in range(args.block):
                batch = batches[k % len(batches)]
                k += 1
                t0 = time.perf_counter()
                runners[spec](batch)
                mine.append((time.perf_counter() - t0) * 1e3)
            times[spec] += mine
            rounds[spec].append(statistics.median(mine))
    info = describe(torch.device("cpu"))
    print(f"{Path(args.checkpoint).name} on {args.split}, batch 1, {info.line()}")
    print(f"{'backend':20s} {'median ms':>10s} {'p90 ms':>8s} {'round medians':>20s} {'FPS':>6s}")
    out = {"machine": info.line(), "checkpoint": args.checkpoint, "split": args.split, "backends": {}}
    for spec, ts in times.items():
        ts = sorted(ts)
        med, p90 = statistics.median(ts), ts[min(len(ts) - 1, int(0.9 * len(ts)))]
        lo, hi = min(rounds[spec]), max(rounds[spec])
        print(f"{spec:20s} {med:10.1f} {p90:8.1f} {lo:9.1f} - {hi:8.1f} {1e3 / med:6.2f}")
        out["backends"][spec] = {"median_ms": med, "p90_ms": p90, "round_median_min_ms": lo, "round_median_max_ms": hi}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
