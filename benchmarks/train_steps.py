"""Training-step time of two sides, each in its own process, the processes alternated: the one harness.

A side is a checkout of mvfan and a setting. Each round runs one process per side, in turns (the
order reversed every round), so that a noisy machine hits both alike. Every process builds the
config's model with its checkout's code, lays its 2D networks out by the kernel plan its setting
asks for (``train.kernels``; code older than kernel plans: channels_last, as its trainer ran), and
times optimizer steps as ``mvfan train`` takes them (forward under autocast, loss, backward,
gradient clip 10, AdamW; torch's deterministic kernels; freed memory kept for reuse) on batches of
the split's training frames, after 2 untimed steps. It prints each process's median step time and
peak resident memory, and the ratio of the medians over the rounds.

``--compare`` names what the two sides differ in (A against B):

* ``checkouts``: the code, ``--after DIR`` against ``--before DIR`` (two checkouts, e.g. main after
  and before a change; their mvfan/ goes first on PYTHONPATH);
* ``heap``: every large block from the heap (glibc's mmap off for the main heap, what the ``mvfan``
  commands do, mvfan/engine/memory.py) against blocks above 32 MB mmapped afresh (glibc's
  M_MMAP_MAX default);
* ``kernels``: two ``train.kernels`` settings, ``--kernels A,B`` (default ``auto,native``: the plan
  measured for this machine against channels_last with torch's kernels);
* ``layout``: channels_last against the default layout (torch's kernels);
* ``precision``: bf16 autocast against fp32, each with the kernels ``auto`` picks for it;
* ``deterministic``: torch's deterministic kernels against its default ones.

The frames come from ``--data-root`` (or, for an Astyx config, ``$MVFAN_ASTYX_ROOT``), or are
simulated with ``--simulate N``. ``benchmarks/bench_train.py`` profiles the stages and the FLOP
floor of one setting's steps in one process.

    python benchmarks/train_steps.py --compare checkouts --before /tmp/before --after . \\
        --config astyx_pointpillars --precision bf16 --data-root ../shared/datasets/astyx_hires2019 --split dev_train
    python benchmarks/train_steps.py --compare heap --config astyx_mvfan --precision bf16 --rounds 2 \\
        --data-root ../shared/datasets/astyx_hires2019 --split dev_train
    python benchmarks/train_steps.py --compare kernels --config demo --simulate 60 --batch-size 8
    ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 python benchmarks/train_steps.py ...
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Callable, Dict, List, Tuple

COMPARISONS = ("checkouts", "heap", "kernels", "layout", "precision", "deterministic")
ASTYX_ROOT_ENV = "MVFAN_ASTYX_ROOT"


def make_step(model, precision: str, device) -> Callable:
    """One optimizer step as `mvfan train` takes it: ``step(batch) -> {stage: seconds}`` (forward, loss,
    backward, optimizer); ``step(batch, clock)`` also hands the backward's span to a stage clock."""
    import time

    import torch

    from mvfan.engine.precision import autocast

    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step(batch, clock=None) -> Dict[str, float]:
        t0 = time.perf_counter()
        with autocast(precision, device):
            out = model(batch.points)
        t1 = time.perf_counter()
        loss = model.loss(out, batch)
        t2 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.total.backward()
        t3 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        t4 = time.perf_counter()
        own = clock.backward_done(t2, t3) if clock is not None else 0.0
        return {"forward": t1 - t0, "loss": t2 - t1, "backward": t3 - t2, "loss_backward": own, "optimizer": t4 - t3}

    return step


def lay_out(model, device, precision: str, kernels: str) -> str:
    """Apply the kernel plan of ``kernels``; returns its description (code without kernel plans: channels_last)."""
    try:
        from mvfan.engine.kernels import apply_plan, choose_plan
    except ImportError:  # code from before kernel plans: its trainer ran channels_last
        model.use_channels_last(device)
        return "channels_last (no kernel plans in this checkout)"
    plan = choose_plan(model, device, precision, kernels, log=lambda m: print(f"train_steps: {m}", file=sys.stderr))
    apply_plan(model, plan)
    return plan.describe()


def worker(job: Dict[str, object]) -> Dict[str, object]:
    """Time the steps of one side in this process (``--worker JOB``); returns its figures."""
    import ctypes
    import resource
    import time

    import torch

    from mvfan.engine.memory import retain_freed_memory

    retain_freed_memory()
    if job["heap"] == "mmap":  # blocks above the 32 MB threshold mmapped again (glibc's M_MMAP_MAX default)
        ctypes.CDLL("libc.so.6").mallopt(-4, 65536)
    if job["threads"]:
        torch.set_num_threads(int(job["threads"]))
    from mvfan.config import load_config
    from mvfan.data.collate import collate
    from mvfan.datasets.build import build_dataset
    from mvfan.model import build_model

    cfg = load_config(str(job["config"]))
    batch = int(job["batch_size"]) or cfg.train.batch_size
    ds = build_dataset(cfg, str(job["split"]), train=True, root=str(job["root"]))
    batches = [collate([ds[(i * batch + j) % len(ds)] for j in range(batch)]) for i in range(6)]
    torch.manual_seed(0)
    device = torch.device("cpu")
    model = build_model(cfg).train()
    layout = lay_out(model, device, str(job["precision"]), str(job["kernels"]))
    torch.use_deterministic_algorithms(bool(job["deterministic"]), warn_only=True)
    torch.utils.deterministic.fill_uninitialized_memory = False
    step = make_step(model, str(job["precision"]), device)
    for b in batches[:2]:
        step(b)
    times = []
    for i in range(int(job["steps"])):
        t = time.perf_counter()
        step(batches[i % len(batches)])
        times.append(time.perf_counter() - t)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "batch_size": batch,
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "layout": layout}


def sides(args: argparse.Namespace, parser: argparse.ArgumentParser) -> List[Tuple[str, Path, Dict[str, object]]]:
    """(name, checkout, settings) of side A and side B."""
    here = Path(__file__).resolve().parents[1]
    base = {"precision": args.precision, "kernels": "auto", "heap": "retained", "deterministic": True}
    a, b = dict(base), dict(base)
    names = {"checkouts": ("after", "before"), "heap": ("heap", "mmap"), "layout": ("channels_last", "default layout"),
             "precision": ("bf16", "fp32"), "deterministic": ("deterministic kernels", "default kernels")}
    if args.compare == "checkouts":
        if not args.before or not args.after:
            parser.error("--compare checkouts needs --before DIR and --after DIR")
        checkouts = (Path(args.after).resolve(), Path(args.before).resolve())  # A is the candidate: after / before
        for flag, path in zip(("--after", "--before"), checkouts):
            if not (path / "mvfan" / "__init__.py").is_file():
                parser.error(f"{flag} {path}: no mvfan/ package there")
    else:
        if args.before or args.after:
            parser.error(f"--before and --after go with --compare checkouts, not --compare {args.compare}")
        checkouts = (here, here)
    if args.compare == "heap":
        b["heap"] = "mmap"
    elif args.compare == "kernels":
        pair = args.kernels.split(",")
        if len(pair) != 2 or any(k not in ("auto", "native", "gemm", "contiguous") for k in pair):
            parser.error(f"--kernels: expected two of auto, native, gemm, contiguous separated by a comma, got {args.kernels!r}")
        a["kernels"], b["kernels"] = pair
        names["kernels"] = (f"kernels {pair[0]}", f"kernels {pair[1]}")
    elif args.compare == "layout":
        a["kernels"], b["kernels"] = "native", "contiguous"
    elif args.compare == "precision":
        a["precision"], b["precision"] = "bf16", "fp32"
    elif args.compare == "deterministic":
        b["deterministic"] = False
    return [(names[args.compare][0], checkouts[0], a), (names[args.compare][1], checkouts[1], b)]


def data_root(args: argparse.Namespace, parser: argparse.ArgumentParser, tmp: Path) -> str:
    """The dataset the steps read: --data-root, $MVFAN_ASTYX_ROOT for an Astyx config, or --simulate N frames."""
    if args.simulate:
        if args.data_root:
            parser.error("give one of --data-root and --simulate")
        from mvfan.config import load_config
        from mvfan.sim import write_dataset

        write_dataset(load_config(args.config).data.dataset, tmp / "sim", args.simulate, seed=0, progress=False)
        return str(tmp / "sim")
    if args.data_root:
        return str(Path(args.data_root).resolve())
    if os.environ.get(ASTYX_ROOT_ENV) and args.config.startswith("astyx"):
        return str(Path(os.environ[ASTYX_ROOT_ENV]).resolve())
    parser.error(f"no frames to train on: give --data-root DIR (for an Astyx config, or set {ASTYX_ROOT_ENV}=DIR), "
                 "or --simulate N for N simulated frames")
    raise AssertionError  # parser.error exits


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--compare", choices=COMPARISONS, required=True, help="what sides A and B differ in (see above)")
    parser.add_argument("--before", help="--compare checkouts: side B, a folder holding mvfan/")
    parser.add_argument("--after", help="--compare checkouts: side A, the candidate")
    parser.add_argument("--kernels", default="auto,native", help="--compare kernels: two train.kernels settings A,B (default auto,native)")
    parser.add_argument("--config", default="astyx_pointpillars", help="built-in config name or YAML file (default astyx_pointpillars)")
    parser.add_argument("--precision", default="fp32", help="fp32 or bf16 (default fp32; both checkouts must know it)")
    parser.add_argument("--steps", type=int, default=8, help="timed steps per process, after 2 untimed (default 8)")
    parser.add_argument("--rounds", type=int, default=3, help="processes per side (default 3)")
    parser.add_argument("--batch-size", type=int, default=2, help="frames per step (default 2; 0: the config's train.batch_size)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads per process (default: torch's choice)")
    parser.add_argument("--data-root", help=f"dataset root (default for an Astyx config: ${ASTYX_ROOT_ENV})")
    parser.add_argument("--simulate", type=int, metavar="N", help="train on N simulated frames instead of a dataset")
    parser.add_argument("--split", default="train", help="split to train on (default train; the Astyx release has dev_train)")
    parser.add_argument("--worker", metavar="JOB", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    pair = sides(args, parser)
    with tempfile.TemporaryDirectory(prefix="mvfan-train-steps-") as tmp:
        root = data_root(args, parser, Path(tmp))
        figures: Dict[str, List[Dict[str, object]]] = {name: [] for name, _, _ in pair}
        for r in range(args.rounds):
            for name, checkout, setting in (pair if r % 2 == 0 else pair[::-1]):
                job = dict(setting, config=args.config, steps=args.steps, batch_size=args.batch_size, threads=args.threads,
                           root=root, split=args.split)
                env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(checkout)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
                proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--compare", args.compare, "--worker",
                                       json.dumps(job)], env=env, capture_output=True, text=True, cwd=tmp)
                if proc.returncode != 0:
                    print(proc.stderr[-3000:], file=sys.stderr)
                    return 1
                rec = json.loads(proc.stdout.strip().splitlines()[-1])
                figures[name].append(rec)
                print(f"round {r + 1} {name}: {rec['median_s'] * 1000:.0f} ms/step ({rec['min_s'] * 1000:.0f}-{rec['max_s'] * 1000:.0f}), "
                      f"{rec['batch_size'] / rec['median_s']:.3f} frames/s, peak RSS {rec['peak_mb']:.0f} MB; {rec['layout']}", flush=True)
    (a, _, _), (b, _, _) = pair
    med = {n: statistics.median(x["median_s"] for x in v) for n, v in figures.items()}
    peak = {n: statistics.median(x["peak_mb"] for x in v) for n, v in figures.items()}
    batch = figures[a][0]["batch_size"]
    print(f"{args.config}, batch {batch}: {a} {batch / med[a]:.3f} frames/s, {b} {batch / med[b]:.3f} frames/s; "
          f"{a} / {b}: throughput {med[b] / med[a]:.2f}, peak memory {peak[a] / peak[b]:.2f} (medians over {args.rounds} rounds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
