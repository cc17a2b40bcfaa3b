"""The `mvfan bench` command (latency per frame; see :mod:`mvfan.bench`)."""

from __future__ import annotations

import argparse
import json

from mvfan.cli.args import add_no_progress
from mvfan.errors import MvfanError

__all__ = ["add_bench"]

BENCH_HELP = """\
End-to-end inference latency per frame (pre-processing, network, decoding and NMS) of
PointPillars and MVFAN on VoD single-scan, VoD 5-scan and Astyx inputs, at the precision this
machine computes fastest (auto; or fp32, bf16): median and p90 over the timed frames after
warm-up, a per-stage breakdown, peak memory, and the MVFAN / PointPillars ratio of the same run.
--backends adds ONNX Runtime and OpenVINO (the network exported in memory; OpenVINO also int8,
NNCF-quantised on the input's first frames). Each configuration runs in its own process; the
processes of one input time their frames in alternating blocks, so that machine noise hits every
model and backend alike. The output names the machine (CPU, instruction sets, precision) and each
backend with its version and precision. VoD inputs are simulated; Astyx inputs are the frames of
the release that --astyx-root or the environment variable MVFAN_ASTYX_ROOT names (a simulated
one, `mvfan simulate --format astyx`, works too). --scaling times Astyx-like frames of 250 to
10k points instead, drawn from that release.
"""


def add_bench(sub: argparse._SubParsersAction) -> None:
    from mvfan.bench import BACKEND_PRECISIONS, BACKENDS, INPUTS, MODELS, PRECISIONS, SCALING_POINTS

    p = sub.add_parser("bench", help="inference latency per frame of PointPillars and MVFAN (median, p90, stages, memory)",
                       description=BENCH_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--inputs", default=",".join(INPUTS), help=f"comma-separated inputs (default {','.join(INPUTS)})")
    p.add_argument("--models", default=",".join(MODELS), help=f"comma-separated models (default {','.join(MODELS)})")
    p.add_argument("--precisions", default="auto", help=f"comma-separated precisions of {','.join(PRECISIONS)} (default auto: bf16 "
                   "where this machine computes it natively, else fp32); each backend runs those it has: "
                   + "; ".join(f"{b} {'/'.join(ps)}" for b, ps in BACKEND_PRECISIONS.items())
                   + " (int8: calibrated with NNCF on the input's first frames, the other layers at auto)")
    p.add_argument("--backends", default="torch", help=f"comma-separated runtimes of {','.join(BACKENDS)} (default torch); "
                   "onnxruntime and openvino run the network exported in memory (docs/deploy.md; pip install 'mvfan[deploy]'), "
                   "alternated with the others like the models")
    p.add_argument("--frames", type=int, default=30, help="timed frames per configuration (default 30)")
    p.add_argument("--warmup", type=int, default=5, help="untimed frames first (default 5)")
    p.add_argument("--astyx-root", help="the Astyx HiRes2019 release, for the astyx input and --scaling (default: $MVFAN_ASTYX_ROOT)")
    p.add_argument("--astyx-split", help="Astyx split list to read (default dev_val when listed, else train)")
    p.add_argument("--reference", action="store_true", help="time the plain model instead of the optimised inference path")
    p.add_argument("--default-malloc", action="store_true",
                   help="keep glibc's malloc defaults in the workers instead of retaining freed memory (mvfan/engine/memory.py)")
    p.add_argument("--threads", type=int, default=0, help="torch threads per worker (default: torch's choice)")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:1, ...")
    p.add_argument("--scaling", action="store_true", help="latency and peak memory against points per frame (Astyx-like frames)")
    p.add_argument("--points", default=",".join(str(n) for n in SCALING_POINTS),
                   help="points per frame for --scaling (default 250,1000,2000,5000,10000)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object {\"machine\": {...}, INPUT: {MODEL: {PRECISION: {...}}}}")
    add_no_progress(p)
    p.set_defaults(run=run_bench)


def run_bench(args: argparse.Namespace) -> int:
    import sys

    from mvfan.bench import BACKENDS, INPUTS, MODELS, PRECISIONS, BenchOptions, format_results, run_bench as bench, split_names

    try:
        points = [int(t) for t in args.points.split(",") if t.strip()]
    except ValueError:
        raise MvfanError(f"--points: expected comma-separated integers, got {args.points!r}") from None
    if not points or min(points) < 1:
        raise MvfanError(f"--points: expected positive point counts, got {args.points!r}")
    if args.device.split(":")[0] not in ("cpu", "cuda"):
        raise MvfanError(f"--device: expected cpu or cuda[:N], got {args.device!r}")
    opts = BenchOptions(
        inputs=split_names(args.inputs, INPUTS, "inputs"), models=split_names(args.models, MODELS, "models"),
        backends=split_names(args.backends, BACKENDS, "backends"),
        precisions=split_names(args.precisions, PRECISIONS, "precisions"), frames=args.frames, warmup=args.warmup,
        astyx_root=args.astyx_root, astyx_split=args.astyx_split, reference=args.reference, threads=args.threads,
        retain_memory=not args.default_malloc,
        device=args.device, scaling=args.scaling, scaling_points=points, progress=not args.no_progress and not args.json,
    )
    from mvfan.reliability import Interrupted

    log = (lambda msg: print(msg, file=sys.stderr)) if args.json else print
    try:
        results = bench(opts, log=log)
    except Interrupted as err:  # run_bench has stopped its worker processes and removed its inputs
        raise err.note("no figures; the worker processes are stopped")
    print(json.dumps(results, indent=1) if args.json else format_results(results))
    return 0
