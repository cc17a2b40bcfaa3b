"""`mvfan predict` over a long simulated split: resident memory, open files, threads and latency, frame by frame.

    python benchmarks/predict_stream.py --frames 10000 [--config demo] [--batch-size 1] [--score-threshold S]
                                        [--keep] [--work DIR] [--json FILE]

Simulates FRAMES View-of-Delft frames (one split, ``all``), writes a checkpoint of CONFIG (a built-in
config, or ``tiny``: the tiny MVFAN of tests/support/engine_helpers.py) with random weights (memory and
time do not depend on the weights' values, only on how many boxes pass the score threshold), and
runs `mvfan predict` on that split in this process (mvfan.cli.main, as the command line runs it,
the heap setting of mvfan/engine/memory.py included). After every batch it records the resident
memory (VmRSS), the open file descriptors (/proc/self/fd), the threads (/proc/self/status) and
the time since the previous batch returned (reading the frame, inference, decoding, writing the
previous frame's file), and the model's own time.

Prints (and with --json writes) RSS before the first frame, after the warm-up, at its peak
(VmHWM) and at the end, the growth after the warm-up (end minus after warm-up, and the
least-squares slope in KB per 1,000 frames), fds and threads (first, min, max, end), and the
latency p50 / p99 / max per frame. ``--keep`` also holds every frame's detections in a list until
the end, as `mvfan predict` did before it wrote each file as it came: a leak, to check that the
figures see one. Linux only (/proc).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List

PROJECT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT / "tests"))

_PAGE = os.sysconf("SC_PAGE_SIZE")


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * _PAGE / 2**20


def _status(key: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise KeyError(key)


def _fds() -> int:
    return len(os.listdir("/proc/self/fd")) - 1  # listdir's own descriptor


def _percentile(values: List[float], q: float) -> float:
    ordered = sorted(values)
    pos = (len(ordered) - 1) * q
    lo, hi = int(pos), min(int(pos) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)


def _slope(xs: List[float], ys: List[float]) -> float:
    """Least-squares slope of ys over xs."""
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    den = sum((x - mx) ** 2 for x in xs)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / den if den else 0.0


def prepare(work: Path, frames: int, config: str) -> Path:
    """The simulated split and a random-weight checkpoint of ``config`` reading it; returns the checkpoint."""
    import torch

    from mvfan.config import config_to_dict, load_config
    from mvfan.engine.checkpoint import save_checkpoint
    from mvfan.model import build_model
    from mvfan.sim import write_dataset
    from mvfan.sim.dataset import write_split_lists

    data = work / "data"
    if not (data / "ImageSets" / "all.txt").is_file():
        write_dataset("vod", data, frames, seed=0, progress=False, val_fraction=0.0, overwrite=True)
        ids = (data / "ImageSets" / "train.txt").read_text().split()
        write_split_lists(data / "ImageSets", {"all": ids})
    if config == "tiny":
        from support.engine_helpers import TINY

        cfg = load_config("vod_mvfan", TINY + [f"data.root={data}"])
    else:
        cfg = load_config(config, [f"data.root={data}"])
    torch.manual_seed(0)
    return save_checkpoint(work / f"{config}.pt", {"config": config_to_dict(cfg), "model": build_model(cfg).state_dict()})


def run_stream(checkpoint: Path, out: Path, batch_size: int, score_threshold: float = None, keep: bool = False,
               warmup: int = 200, precision: str = "auto") -> Dict[str, Any]:
    """Run `mvfan predict` on split ``all`` in this process and return the figures (module docstring)."""
    import mvfan.engine.inference as inference
    from mvfan.cli import main

    real = inference.predict_batch
    rows: List[Dict[str, float]] = []
    kept: List[Any] = []
    first: Dict[str, float] = {}

    def measured(model, batch, device, precision, decoding=None):
        if not first:
            first.update(rss=_rss_mb(), fds=_fds(), threads=_status("Threads"), t=time.perf_counter())
        t0 = time.perf_counter()
        detections = real(model, batch, device, precision, decoding)
        t1 = time.perf_counter()
        if keep:
            kept.extend(detections)
        rows.append({"t": t1, "model_s": t1 - t0, "frames": len(detections), "rss": _rss_mb(), "fds": _fds(),
                     "threads": _status("Threads")})
        return detections

    args = ["predict", "--checkpoint", str(checkpoint), "--split", "all", "--out", str(out), "--batch-size", str(batch_size),
            "--no-progress", "--overwrite", "--precision", precision]
    if score_threshold is not None:
        args += ["--score-threshold", str(score_threshold)]
    inference.predict_batch = measured
    start = time.perf_counter()
    try:
        status = main(args)
    finally:
        inference.predict_batch = real
    wall = time.perf_counter() - start
    if status != 0:
        raise SystemExit(f"mvfan predict exited {status}")
    done = [0]
    for row in rows:
        done.append(done[-1] + row["frames"])
    frames = done[-1]
    # Time per frame: from the previous batch's return (the first: from its own start) to this one's.
    previous = [first["t"]] + [r["t"] for r in rows[:-1]]
    per_frame_ms = [(r["t"] - p) * 1e3 / r["frames"] for r, p in zip(rows, previous)]
    model_ms = [r["model_s"] * 1e3 / r["frames"] for r in rows]
    warm = next(i for i, n in enumerate(done[1:]) if n >= min(warmup, frames))
    after = rows[warm:]
    return {
        "frames": frames, "batch_size": batch_size, "keep": keep, "warmup_frames": done[warm + 1], "wall_s": round(wall, 1),
        "malloc": os.environ.get("MVFAN_MALLOC", "retain (mvfan's default)"),
        "rss_mb": {"start": round(first["rss"], 1), "after_warmup": round(rows[warm]["rss"], 1),
                   "peak": round(_status("VmHWM") / 1024, 1), "end": round(rows[-1]["rss"], 1),
                   "growth_after_warmup": round(rows[-1]["rss"] - rows[warm]["rss"], 2),
                   "slope_kb_per_1000_frames": round(_slope([done[i + 1] for i in range(warm, len(rows))],
                                                            [r["rss"] for r in after]) * 1024 * 1000, 1)},
        "fds": {"start": first["fds"], "min": min(r["fds"] for r in rows), "max": max(r["fds"] for r in rows),
                "end": rows[-1]["fds"], "after_warmup": rows[warm]["fds"]},
        "threads": {"start": first["threads"], "min": min(r["threads"] for r in rows), "max": max(r["threads"] for r in rows),
                    "end": rows[-1]["threads"], "after_warmup": rows[warm]["threads"]},
        "latency_ms": {"p50": round(_percentile(per_frame_ms, 0.5), 2), "p99": round(_percentile(per_frame_ms, 0.99), 2),
                       "max": round(max(per_frame_ms), 2)},
        "model_ms": {"p50": round(_percentile(model_ms, 0.5), 2), "p99": round(_percentile(model_ms, 0.99), 2)},
        "rss_trace_mb": [round(rows[i]["rss"], 2) for i in range(0, len(rows), max(1, len(rows) // 50))],
    }


def format_figures(fig: Dict[str, Any], machine: str) -> str:
    r, f, t, lat = fig["rss_mb"], fig["fds"], fig["threads"], fig["latency_ms"]
    return "\n".join([
        f"machine: {machine}",
        f"{fig['frames']} frames, batch {fig['batch_size']}, heap: {fig['malloc']}{', detections kept (leak)' if fig['keep'] else ''}, "
        f"{fig['wall_s']} s",
        f"RSS MB: start {r['start']}, after {fig['warmup_frames']} frames {r['after_warmup']}, peak {r['peak']}, end {r['end']} "
        f"(growth after warm-up {r['growth_after_warmup']} MB; slope {r['slope_kb_per_1000_frames']} KB per 1,000 frames)",
        f"open fds: start {f['start']}, min {f['min']}, max {f['max']}, end {f['end']}; "
        f"threads: start {t['start']}, min {t['min']}, max {t['max']}, end {t['end']}",
        f"latency per frame ms: p50 {lat['p50']}, p99 {lat['p99']}, max {lat['max']} "
        f"(model alone: p50 {fig['model_ms']['p50']}, p99 {fig['model_ms']['p99']})",
    ])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=10000)
    parser.add_argument("--config", default="demo", help="a built-in model config, or tiny (default demo)")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--score-threshold", type=float, help="predict's --score-threshold (default: the config's)")
    parser.add_argument("--precision", default="auto", help="predict's --precision (default auto)")
    parser.add_argument("--warmup", type=int, default=200, help="frames after which memory must stay flat (default 200)")
    parser.add_argument("--keep", action="store_true", help="hold every frame's detections until the end (a leak)")
    parser.add_argument("--work", help="folder for the data, checkpoint and detections (default: a temporary one; "
                        "an existing one's data is reused)")
    parser.add_argument("--json", dest="json_file", help="also write the figures as JSON")
    args = parser.parse_args(argv)
    if not sys.platform.startswith("linux"):
        raise SystemExit("predict_stream.py reads /proc: Linux only")
    with tempfile.TemporaryDirectory(prefix="mvfan-stream-") as tmp:
        work = Path(args.work) if args.work else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        checkpoint = prepare(work, args.frames, args.config)
        fig = run_stream(checkpoint, work / "detections", args.batch_size, args.score_threshold, args.keep, args.warmup, args.precision)
    import torch

    from mvfan.engine.machine import describe

    machine = describe(torch.device("cpu")).line()
    fig["machine"], fig["config"] = machine, args.config
    print(format_figures(fig, machine))
    if args.json_file:
        Path(args.json_file).write_text(json.dumps(fig, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
