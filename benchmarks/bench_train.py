"""Where a training step's time goes, stage by stage, and how far it is from the FLOP floor.

Times optimizer steps of a config (forward, loss, backward, clip, AdamW: the step of
benchmarks/train_steps.py, as `mvfan train` takes it) on simulated data (or the real frames with
--data-root) in one process, with the kernels of one ``train.kernels`` setting, and splits them into
stages, forward and backward: the view networks, the Positional Map, the radar backbone, the BEV
backbone, the head, the loss and the optimizer (backward times are the spans between the gradients
reaching successive stage outputs, so the scatter between two stages counts to the later one).
``--floor`` also counts a step's FLOPs (torch's FLOP counter) and divides them by the machine's
matrix-product peak, measured in the same process. To compare two settings (kernels, layout,
precision, deterministic kernels, heap) or two checkouts, time them in alternating processes with
benchmarks/train_steps.py.

    python benchmarks/bench_train.py --config demo --steps 20
    python benchmarks/bench_train.py --config astyx_pointpillars --batch-size 2 \\
        --data-root ../shared/datasets/astyx_hires2019 --split dev_train --floor

Prints the machine (CPU, instruction sets, precision), the plan, and the stage table.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Dict, List

import torch

from mvfan.config import load_config
from mvfan.data.collate import collate
from mvfan.datasets.build import build_dataset
from mvfan.engine.kernels import KERNEL_SETTINGS
from mvfan.engine.machine import describe
from mvfan.engine.memory import retain_freed_memory
from mvfan.engine.precision import resolve_precision
from mvfan.model import build_model
from mvfan.sim import write_dataset

from train_steps import lay_out, make_step  # benchmarks/train_steps.py: the one training step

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
    parser.add_argument("--kernels", default="auto", help=f"the train.kernels setting ({', '.join(KERNEL_SETTINGS)}; default auto)")
    parser.add_argument("--steps", type=int, default=20, help="timed steps (at least 3; default 20)")
    parser.add_argument("--batch-size", type=int, default=None, help="default: the config's train.batch_size")
    parser.add_argument("--precision", default=None, help="default: the config's train.precision (auto: by the machine)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--data-root", default=None, help="a real dataset root (default: simulated frames)")
    parser.add_argument("--split", default="train")
    parser.add_argument("--floor", action="store_true", help="also count a step's FLOPs, measure the matrix-product peak of this "
                        "machine in its precision, and print the FLOP floor of a step against its median time")
    args = parser.parse_args()
    if args.kernels not in KERNEL_SETTINGS:
        parser.error(f"--kernels: expected one of {', '.join(KERNEL_SETTINGS)}, got {args.kernels!r}")
    if args.threads:
        torch.set_num_threads(args.threads)
    # As `mvfan train` runs: freed memory kept for reuse (MVFAN_MALLOC=default: glibc's defaults).
    retained = retain_freed_memory()
    device = torch.device("cpu")
    cfg = load_config(args.config)
    batch_size = args.batch_size or cfg.train.batch_size
    precision, why = resolve_precision(args.precision or cfg.train.precision, device)

    with tempfile.TemporaryDirectory() as tmp:
        root = args.data_root
        if root is None:
            root = str(Path(tmp) / "sim")
            write_dataset(cfg.data.dataset, root, max(60, 2 * batch_size), seed=0, progress=False)
        ds = build_dataset(cfg, args.split, train=True, root=root)
        batches = [collate([ds[(i * batch_size + j) % len(ds)] for j in range(batch_size)]) for i in range(8)]
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.utils.deterministic.fill_uninitialized_memory = False
    torch.manual_seed(0)
    model = build_model(cfg).train()
    layout = lay_out(model, device, precision, args.kernels)
    step = make_step(model, precision, device)
    for b in batches[:2]:  # warm-up
        step(b)
    print(f"machine: {describe(device).line()}")
    print(f"config {args.config}, batch {batch_size}, precision {precision} ({why}), {layout}, freed memory "
          f"{'kept' if retained else 'returned (glibc defaults)'}")
    step_s = profile(model, step, batches, args.steps, batch_size)
    if args.floor:
        floor(step, batches[0], precision, step_s, batch_size)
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


def profile(model, run_step, batches, steps: int, batch_size: int) -> float:
    """Median time per stage over ``steps`` steps, forward and backward; returns a step's time, the sum of those medians (s)."""
    clock = StageClock(model)
    totals: Dict[str, List[float]] = {}
    for i in range(max(3, steps)):
        for k, v in run_step(batches[i % len(batches)], clock).items():
            totals.setdefault(k, []).append(v)
    clock.remove()
    med = {k: statistics.median(v) for k, v in totals.items()}
    step_s = med["forward"] + med["loss"] + med["backward"] + med["optimizer"]
    print(f"where a step goes (median ms over {len(totals['forward'])} steps, batch {batch_size}; {step_s * 1000:.0f} ms a step):")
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
    return step_s


if __name__ == "__main__":
    main()
