"""Training-step throughput of two settings compared in one process, and where a step's time goes.

Times optimizer steps (forward, loss, backward, clip, AdamW) of a config on simulated data (or the
real Astyx frames with --data-root) under two settings, alternating blocks of 5 steps so that
machine noise hits both alike:

* ``--compare deterministic``: torch's deterministic kernels (what `mvfan train` uses on the CPU)
  against the default kernels;
* ``--compare layout``: the 2D networks in channels_last against the default layout (torch's kernels);
* ``--compare precision``: bf16 autocast against fp32, both with the kernels ``auto`` picks for each;
* ``--compare kernels``: two kernel settings of ``train.kernels`` (``--kernels A,B``, default
  ``auto,native``: the plan measured for this machine against channels_last with torch's kernels).

``--profile`` then times the stages of setting A's steps, forward and backward: the view networks,
the Positional Map, the radar backbone, the BEV backbone, the head, the loss and the optimizer
(backward times are the spans between the gradients reaching successive stage outputs, so the
scatter between two stages counts to the later one). ``--floor`` counts a step's FLOPs (torch's
FLOP counter) and divides them by the machine's matrix-product peak, measured in the same process.

    python benchmarks/bench_train.py --config demo --steps 20
    python benchmarks/bench_train.py --config astyx_pointpillars --compare kernels --batch-size 2 \\
        --data-root ../shared/datasets/astyx_hires2019 --split dev_train --profile

Prints the machine (CPU, instruction sets, precision), frames per second of each setting and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Dict, List

import torch

from mvfan.config import load_config
from mvfan.data.build import build_dataset
from mvfan.data.collate import collate
from mvfan.engine.kernels import KERNEL_SETTINGS, apply_plan, choose_plan
from mvfan.engine.machine import describe
from mvfan.engine.memory import retain_freed_memory
from mvfan.engine.precision import autocast, resolve_precision
from mvfan.model import build_model
from mvfan.sim import write_dataset

STAGES = ("bev_view", "cyl_view", "pos_map", "radar_backbone", "backbone", "head")


def _tensors(obj) -> List[torch.Tensor]:
    """The tensors requiring grad in a stage's output (tensors, dataclasses, tuples)."""
    if isinstance(obj, torch.Tensor):
        return [obj] if obj.requires_grad else []
    if is_dataclass(obj):
        return [t for f in fields(obj) for t in _tensors(getattr(obj, f.name))]
    if isinstance(obj, (tuple, list)):
        return [t for o in obj for t in _tensors(o)]
    return []


class StageClock:
    """Forward and backward time per top-level stage of an MVFAN, from module and tensor hooks."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.fwd: Dict[str, List[float]] = {}
        self.bwd: Dict[str, List[float]] = {}
        self._start: Dict[str, float] = {}
        self._grad_at: Dict[str, float] = {}
        self.handles = []
        for name in STAGES:
            module = getattr(model, name, None)
            if module is not None:
                self.handles.append(module.register_forward_pre_hook(self._pre(name)))
                self.handles.append(module.register_forward_hook(self._post(name)))

    def _pre(self, name):
        def hook(module, args):
            self._start[name] = time.perf_counter()
        return hook

    def _post(self, name):
        def hook(module, args, output):
            self.fwd.setdefault(name, []).append(time.perf_counter() - self._start[name])
            for t in _tensors(output):
                t.register_hook(self._on_grad(name))
        return hook

    def _on_grad(self, name):
        def hook(grad):
            self._grad_at.setdefault(name, time.perf_counter())
        return hook

    def backward_done(self, start: float, end: float) -> float:
        """Turn one backward's hook times into per-stage spans; returns the loss's own backward."""
        marks = sorted(self._grad_at.items(), key=lambda kv: kv[1])
        for (name, t), nxt in zip(marks, marks[1:] + [(None, end)]):
            self.bwd.setdefault(name, []).append(nxt[1] - t)
        self._grad_at.clear()
        return (marks[0][1] if marks else end) - start

    def remove(self) -> None:
        for h in self.handles:
            h.remove()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="demo")
    parser.add_argument("--compare", choices=("deterministic", "layout", "precision", "kernels"), default="kernels")
    parser.add_argument("--kernels", default="auto,native", help="--compare kernels: two train.kernels settings A,B (default auto,native)")
    parser.add_argument("--steps", type=int, default=20, help="timed steps per setting, in blocks of 5 (rounded down, at least 5; default 20)")
    parser.add_argument("--batch-size", type=int, default=None, help="default: the config's train.batch_size")
    parser.add_argument("--precision", default=None, help="default: the config's train.precision (auto: by the machine)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--data-root", default=None, help="a real dataset root (default: simulated frames)")
    parser.add_argument("--split", default="train")
    parser.add_argument("--profile", action="store_true", help="then time the stages of setting A, forward and backward")
    parser.add_argument("--floor", action="store_true", help="then count setting A's FLOPs per step, measure the matrix-product "
                        "peak of this machine in its precision, and print the FLOP floor of a step against its median time")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    # As `mvfan train` runs: freed memory kept for reuse (MVFAN_MALLOC=default: glibc's defaults).
    retained = retain_freed_memory()
    device = torch.device("cpu")
    cfg = load_config(args.config)
    batch_size = args.batch_size or cfg.train.batch_size
    precision, why = resolve_precision(args.precision or cfg.train.precision, device)
    kernel_pair = args.kernels.split(",")
    if len(kernel_pair) != 2 or any(k not in KERNEL_SETTINGS for k in kernel_pair):
        parser.error(f"--kernels: expected two of {', '.join(KERNEL_SETTINGS)} separated by a comma, got {args.kernels!r}")

    with tempfile.TemporaryDirectory() as tmp:
        root = args.data_root
        if root is None:
            root = str(Path(tmp) / "sim")
            write_dataset(cfg.data.dataset, root, max(60, 2 * batch_size), seed=0, progress=False)
        ds = build_dataset(cfg, args.split, train=True, root=root)
        batches = [collate([ds[(i * batch_size + j) % len(ds)] for j in range(batch_size)]) for i in range(8)]
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.utils.deterministic.fill_uninitialized_memory = False
    names = {"deterministic": ("deterministic kernels", "default kernels"), "layout": ("channels_last", "default layout"),
             "precision": ("bf16", "fp32"), "kernels": (f"kernels {kernel_pair[0]}", f"kernels {kernel_pair[1]}")}[args.compare]
    precisions = {True: precision, False: precision}
    if args.compare == "precision":
        precisions = {True: "bf16", False: "fp32"}
    settings = {True: kernel_pair[0], False: kernel_pair[1]} if args.compare == "kernels" else {True: "auto", False: "auto"}
    if args.compare == "layout":
        settings = {True: "native", False: "contiguous"}
    models = {}
    for setting in (True, False):
        torch.manual_seed(0)
        model = build_model(cfg).train()
        plan = choose_plan(model, device, precisions[setting], settings[setting], log=lambda m: print(f"bench_train: {m}", file=sys.stderr))
        apply_plan(model, plan)
        print(f"  {names[0 if setting else 1]}: {precisions[setting]}, {plan.describe()}")
        models[setting] = (model, torch.optim.AdamW(model.parameters(), lr=1e-4))

    def step(setting: bool, batch, clock: StageClock = None) -> Dict[str, float]:
        model, opt = models[setting]
        t0 = time.perf_counter()
        with autocast(precisions[setting], device):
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
    fps = {k: batch_size / statistics.median(v) for k, v in times.items()}
    print(f"machine: {describe(device).line()}")
    print(f"config {args.config}, batch {batch_size}, precision {precision if args.compare != 'precision' else 'bf16 vs fp32'} "
          f"({why}), freed memory {'kept' if retained else 'returned (glibc defaults)'}, "
          f"{len(times[True])} steps per setting (median; min-max ms)")
    for setting, name in zip((True, False), names):
        ms = [1000 * v for v in times[setting]]
        print(f"  {name + ':':<24} {fps[setting]:6.3f} frames/s ({statistics.median(ms):.0f} ms/step; {min(ms):.0f}-{max(ms):.0f})")
    print(f"  {names[0]} / {names[1]} throughput: {fps[True] / fps[False]:.3f}")
    if args.profile:
        profile(models[True][0], lambda b, c: step(True, b, c), batches, args.steps, batch_size)
    if args.floor:
        floor(lambda b: step(True, b), batches[0], precisions[True], statistics.median(times[True]), batch_size)
    torch.use_deterministic_algorithms(False)


def floor(run_step, batch, precision: str, step_s: float, batch_size: int) -> None:
    """FLOPs of one step (torch's FLOP counter: convolutions and matrix products, forward and backward)
    over the peak of a large matrix product on this machine (torch's GEMM, best of 5, same threads)."""
    from torch.utils.flop_counter import FlopCounterMode, register_flop_formula

    try:  # the GEMM weight gradients accumulate with in-place addmm_, which the counter does not know
        @register_flop_formula(torch.ops.aten.addmm_)
        def _addmm_(self_shape, a_shape, b_shape, *args, out_shape=None, **kwargs) -> int:
            return 2 * a_shape[0] * a_shape[1] * b_shape[1]
    except RuntimeError:  # registered already
        pass
    with FlopCounterMode(display=False) as counter:
        run_step(batch)
    flops = counter.get_total_flops()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    a, b = torch.randn(4096, 4096).to(dtype), torch.randn(4096, 4096).to(dtype)
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(5))
    peak = 2 * 4096 ** 3 / best
    floor_s = flops / peak
    print(f"\nFLOP floor ({precision}): {flops / 1e9:.0f} GFLOP a step ({flops / batch_size / 1e9:.0f} a frame), "
          f"matrix-product peak {peak / 1e9:.0f} GFLOP/s -> floor {1000 * floor_s:.0f} ms a step; "
          f"measured {1000 * step_s:.0f} ms = {step_s / floor_s:.2f} x the floor")


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def profile(model, run_step, batches, steps: int, batch_size: int) -> None:
    """Median time per stage over ``steps`` steps of the given setting, forward and backward."""
    clock = StageClock(model)
    totals: Dict[str, List[float]] = {}
    for i in range(max(3, steps)):
        for k, v in run_step(batches[i % len(batches)], clock).items():
            totals.setdefault(k, []).append(v)
    clock.remove()
    med = {k: statistics.median(v) for k, v in totals.items()}
    step_s = med["forward"] + med["loss"] + med["backward"] + med["optimizer"]
    print(f"\nwhere a step goes (median ms over {len(totals['forward'])} steps, batch {batch_size}; {step_s * 1000:.0f} ms a step):")
    print(f"  {'stage':<16}{'forward':>10}{'backward':>10}")
    fwd_named = bwd_named = 0.0
    for name in STAGES:
        if name in clock.fwd:
            f = statistics.median(clock.fwd[name])
            b = statistics.median(clock.bwd[name]) if name in clock.bwd else 0.0
            fwd_named, bwd_named = fwd_named + f, bwd_named + b
            print(f"  {name:<16}{1000 * f:>10.1f}{1000 * b:>10.1f}")
    print(f"  {'other forward':<16}{1000 * (med['forward'] - fwd_named):>10.1f}{'':>10}")
    print(f"  {'loss':<16}{1000 * med['loss']:>10.1f}{1000 * med['loss_backward']:>10.1f}")
    print(f"  {'optimizer':<16}{1000 * med['optimizer']:>10.1f}")
    print(f"  {'total':<16}{1000 * med['forward'] + 1000 * med['loss']:>10.1f}{1000 * med['backward']:>10.1f}")


if __name__ == "__main__":
    main()
