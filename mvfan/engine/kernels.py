"""Memory layout and convolution kernels of the 2D networks, chosen for the machine by measurement.

Which layout and which weight-gradient kernels are fastest depends on the CPU, the precision and
the layer widths (docs/speed.md, "Every CPU", says by how much and why), so the choice is made per
network part and per machine:

* parts: ``views`` (the ResNets of the BEV and cylinder views) and ``backbone`` (the BEV backbone
  and the anchor head);
* candidates on the CPU: channels_last with torch's kernels (``native``), channels_last with GEMM
  weight gradients (``gemm``, training only) and the default layout (``contiguous``); parts
  narrower than 16 channels stay in the default layout (:func:`mvfan.ops.conv.channels_last_allowed`;
  ops/conv.py says why);
* ``auto`` times every candidate on the part itself, as the model runs it (its real widths, on the
  pillar canvas of a synthetic radar frame on its grid, coarsened to at most :data:`PROBE_PIXELS`
  pixels; forward and backward while training; alternating candidates, median of
  :data:`PROBE_ROUNDS`; the default layout only where it is faster by :data:`CONTIGUOUS_MARGIN`),
  once per machine: the result is cached in ``kernels.json`` under
  ``$MVFAN_CACHE_DIR`` (default ``$XDG_CACHE_HOME/mvfan``, ``~/.cache/mvfan``), keyed by CPU,
  instruction-set limits, threads, torch version, precision and the part's shape;
* on GPUs ``auto`` is channels_last with the library's kernels (cuDNN), without a probe.

Every candidate computes the same function; they differ in float rounding only (summation order).
A training run records its plan in the run folder and the checkpoint and keeps it when resumed.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional, Tuple

import torch
from torch import Tensor, nn

from mvfan.engine.machine import ISA_ENV, describe
from mvfan.engine.precision import autocast
from mvfan.errors import MvfanError
from mvfan.io import write_atomic
from mvfan.model.anchor_head import AnchorHead
from mvfan.ops.conv import WEIGHT_GRADS, Conv2d, ConvTranspose2d, channels_last_allowed
from mvfan.ops.pillar_conv import PillarCanvas
from mvfan.ops.pillarize import Pillars, canvas_axes, pillarize

__all__ = ["KERNEL_SETTINGS", "PARTS", "KernelPlan", "PartPlan", "apply_plan", "cache_path", "choose_plan"]

KERNEL_SETTINGS = ("auto", "native", "gemm", "contiguous")
PARTS = ("views", "backbone")
# The probe runs every network at batch 1 on its whole canvas, up to this many pixels (the Astyx BEV
# canvas of 624 x 496 is probed whole); docs/speed.md, "How the probe was settled", says why.
PROBE_PIXELS = 320_000
PROBE_ROUNDS = 2
# Candidates whose first (warm-up) run took this many times the fastest one's are not timed further.
PRUNE_FACTOR = 3.0
# A part of 16 channels or more runs in the default layout only if the probe finds it this much
# faster than the fastest channels_last candidate: the probe (batch 1) sees too little of that
# layout's cost in training (docs/speed.md, "How the probe was settled").
CONTIGUOUS_MARGIN = 1.25


@dataclass(frozen=True)
class PartPlan:
    """How one part runs: its memory layout and the weight gradients of its convolutions."""

    channels_last: bool
    weight_grad: str = "native"

    def __post_init__(self) -> None:
        if self.weight_grad not in WEIGHT_GRADS:
            raise MvfanError(f"kernel plan: weight_grad must be one of {WEIGHT_GRADS}, got {self.weight_grad!r}")

    @property
    def label(self) -> str:
        layout = "channels_last" if self.channels_last else "contiguous"
        return f"{layout} + GEMM weight gradients" if self.weight_grad == "gemm" else layout


@dataclass(frozen=True)
class KernelPlan:
    """The layout and kernels of each part, and where the choice came from.

    Attributes:
        parts: part name -> :class:`PartPlan` (only the parts the model has).
        source: ``measured``, ``cached`` (measured earlier on this machine), ``set`` (an explicit
            setting) or ``device`` (the GPU rule).
        timings_ms: the probe's median time per part and candidate (a string for candidates left
            out after the warm-up; empty when not measured).
    """

    parts: Dict[str, PartPlan]
    source: str
    timings_ms: Dict[str, Dict[str, object]] = field(default_factory=dict)

    def as_dict(self) -> Dict[str, object]:
        return {"parts": {k: asdict(v) for k, v in self.parts.items()}, "source": self.source, "timings_ms": self.timings_ms}

    @classmethod
    def from_dict(cls, d: Mapping[str, object], source: Optional[str] = None) -> "KernelPlan":
        try:
            parts = {str(k): PartPlan(bool(v["channels_last"]), str(v["weight_grad"])) for k, v in dict(d["parts"]).items()}
            return cls(parts, source or str(d.get("source", "set")), {str(k): dict(v) for k, v in dict(d.get("timings_ms", {})).items()})
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise MvfanError(f"kernel plan: malformed record {d!r}: {e}") from None

    def describe(self) -> str:
        """One line: ``views channels_last, backbone channels_last + GEMM weight gradients (measured)``."""
        return ", ".join(f"{k} {v.label}" for k, v in self.parts.items()) + f" ({self.source})"


# --------------------------------------------------------------------------- applying a plan


def _part_modules(model: nn.Module) -> Dict[str, List[nn.Module]]:
    """The modules of each part of an MVFAN (only parts with 2D networks)."""
    views = [v.resnet for v in (model.bev_view, model.cyl_view) if v is not None and v.resnet is not None]
    parts = {"views": views, "backbone": [model.backbone, model.head]}
    return {k: v for k, v in parts.items() if v}


def _channels_last_allowed(modules: List[nn.Module], device: torch.device) -> bool:
    """Whether a part may run channels_last on ``device``: the rule of :func:`mvfan.ops.conv.channels_last_allowed`
    over the input and output widths of all its 2D convolutions (the head's 1x1 convs aside, which run as one GEMM)."""
    convs = [m for mod in modules if not isinstance(mod, AnchorHead)
             for m in mod.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    return channels_last_allowed((w for c in convs for w in (c.in_channels, c.out_channels)), device)


def _set_part(modules: List[nn.Module], plan: PartPlan) -> None:
    fmt = torch.channels_last if plan.channels_last else torch.contiguous_format
    for mod in modules:
        mod.to(memory_format=fmt)
        for m in mod.modules():
            if isinstance(m, (Conv2d, ConvTranspose2d)):
                m.weight_grad = plan.weight_grad
            if hasattr(m, "channels_last"):  # BevBackbone, MultiScaleResNet: the layout of their inputs
                m.channels_last = plan.channels_last


def apply_plan(model: nn.Module, plan: KernelPlan) -> None:
    """Lay out and configure the model's 2D networks as ``plan`` says (weights stored in that layout)."""
    model = getattr(model, "module", model)
    for name, modules in _part_modules(model).items():
        if name in plan.parts:
            _set_part(modules, plan.parts[name])


# --------------------------------------------------------------------------- choosing a plan


def _candidates(channels_last: bool, training: bool) -> Dict[str, PartPlan]:
    if not channels_last:
        out = {"contiguous": PartPlan(False)}
        if training:
            out["contiguous+gemm"] = PartPlan(False, "gemm")
        return out
    out = {"channels_last": PartPlan(True)}
    if training:
        out["channels_last+gemm"] = PartPlan(True, "gemm")
    out["contiguous"] = PartPlan(False)
    return out


def _fixed(setting: str, channels_last: bool) -> PartPlan:
    cl = channels_last and setting != "contiguous"
    return PartPlan(cl, "gemm" if setting == "gemm" else "native")


def _probe_grid(grid, cap: int):
    """``grid`` with its canvas axes' cells doubled (the longer side first) until the canvas has at most ``cap`` pixels."""
    rows, cols = canvas_axes(grid)
    probe = grid
    while probe.shape[rows] * probe.shape[cols] > cap:
        axis = rows if probe.shape[rows] >= probe.shape[cols] else cols
        cell, upper = list(probe.cell_size), list(probe.upper)
        cell[axis] *= 2  # an odd number of cells: the range grows by half a coarse cell
        upper[axis] = probe.lower[axis] + -(-probe.shape[axis] // 2) * cell[axis]
        probe = dataclasses.replace(probe, cell_size=tuple(cell), upper=tuple(upper))
    return probe


def _probe_inputs(model: nn.Module, part: str, device: torch.device, cap: int) -> List[Tuple[Pillars, int, int]]:
    """What each network of a part reads, as the model feeds it: the pillars of a synthetic radar
    frame (about one pixel in 300 occupied, as on Astyx; at most 1000, batch 1) on the network's grid
    (coarsened to at most ``cap`` pixels), and its canvas and radar-map widths."""
    if part == "views":
        nets = [(v.grid, v.resnet.stage_widths[0], 0) for v in (model.bev_view, model.cyl_view) if v is not None and v.resnet is not None]
    else:
        nets = [(model.bev_grid, model.backbone.in_channels, model.backbone.extra_channels)]
    out = []
    for seed, (grid, channels, extra) in enumerate(nets):
        grid = _probe_grid(grid, cap)
        rows, cols = canvas_axes(grid)
        n = min(1000, max(16, grid.shape[rows] * grid.shape[cols] // 300))
        gen = torch.Generator(device="cpu").manual_seed(seed)
        lower, upper = torch.tensor(grid.lower), torch.tensor(grid.upper)
        coords = lower + torch.rand(n, 3, generator=gen) * (upper - lower) * 0.999  # (n, 3) along the grid's axes
        out.append((pillarize(coords.to(device), torch.tensor([0, n], device=device), grid), channels, extra))
    return out


def _inputs(inputs, device: torch.device, channels_last: bool, training: bool) -> List[Tuple[PillarCanvas, Optional[PillarCanvas]]]:
    gen = torch.Generator(device="cpu").manual_seed(0)
    out = []
    for pillars, channels, extra in inputs:
        values = torch.randn(pillars.num_pillars, channels, generator=gen).to(device).requires_grad_(training)
        radar = PillarCanvas(torch.randn(pillars.num_pillars, extra, generator=gen).to(device), pillars, channels_last) if extra else None
        out.append((PillarCanvas(values, pillars, channels_last), radar))
    return out


def _run_part(part: str, modules: List[nn.Module], inputs: List[Tuple[PillarCanvas, Optional[PillarCanvas]]], precision: str,
              device: torch.device, training: bool, grads: Dict[int, List[Tensor]]) -> None:
    """One forward (and backward) of a part's copy, on pillar canvases as the model runs it."""
    for i, (canvas, radar) in enumerate(inputs):
        with torch.set_grad_enabled(training), autocast(precision, device):
            if part == "views":
                outs = [modules[i].at_pillars(canvas, canvas.pillars)]  # (P, C): the stages, upsampled at the pillars
            else:
                head = modules[-1](modules[0](canvas, radar, concat=False))
                outs = [head.cls_logits, head.box_deltas, head.dir_logits]
        if training:
            if i not in grads:
                gen = torch.Generator(device="cpu").manual_seed(1)
                grads[i] = [torch.randn(o.shape, generator=gen).to(device) for o in outs]
            torch.autograd.backward(outs, [g.to(o.dtype) for o, g in zip(outs, grads[i])])


def _measure(model: nn.Module, part: str, candidates: Dict[str, PartPlan], precision: str, device: torch.device,
             training: bool, cap: int, rounds: int) -> Tuple[Dict[str, float], Dict[str, float]]:
    """(median ms of each candidate timed, warm-up ms of every candidate); candidates far slower
    than the fastest in the warm-up are not timed further."""
    shapes = _probe_inputs(model, part, device, cap)  # the same synthetic pillars for every candidate
    copies: Dict[str, List[nn.Module]] = {}
    inputs: Dict[str, List[Tuple[Tensor, Optional[Tensor]]]] = {}
    for name, plan in candidates.items():
        mods = [copy.deepcopy(m) for m in _part_modules(model)[part]]
        _set_part(mods, plan)
        for m in mods:
            m.train(training)
        copies[name] = mods
        inputs[name] = _inputs(shapes, device, plan.channels_last, training)
    grads: Dict[int, List[Tensor]] = {}

    def run(name: str) -> float:
        start = time.perf_counter()
        _run_part(part, copies[name], inputs[name], precision, device, training, grads)
        return time.perf_counter() - start

    first = {name: run(name) for name in candidates}  # warm-up: oneDNN builds its kernels on first use
    order = [n for n in candidates if first[n] <= PRUNE_FACTOR * min(first.values())]
    times: Dict[str, List[float]] = {name: [] for name in order}
    for r in range(rounds):  # alternating, so that machine noise hits every candidate alike
        for name in (order if r % 2 == 0 else order[::-1]):
            times[name].append(run(name))
    return {name: 1000.0 * statistics.median(v) for name, v in times.items()}, {n: 1000.0 * first[n] for n in candidates}


def _best(ms: Mapping[str, float], candidates: Mapping[str, PartPlan]) -> str:
    """The fastest candidate, the default layout of a wide part only by :data:`CONTIGUOUS_MARGIN`."""
    best = min(ms, key=ms.get)
    cl = [k for k in ms if candidates[k].channels_last]
    if not candidates[best].channels_last and cl:
        fastest_cl = min(cl, key=ms.get)
        if ms[fastest_cl] <= CONTIGUOUS_MARGIN * ms[best]:
            return fastest_cl
    return best


def cache_path() -> Path:
    """Where measured plans are kept: ``$MVFAN_CACHE_DIR/kernels.json`` (default ``$XDG_CACHE_HOME/mvfan``, ``~/.cache/mvfan``)."""
    base = os.environ.get("MVFAN_CACHE_DIR") or os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "mvfan")
    return Path(base) / "kernels.json"


def _cache_key(model: nn.Module, part: str, precision: str, device: torch.device, training: bool, cap: int) -> str:
    info = describe(device)
    grids = [(v.grid, v.resnet.stage_widths) for v in (model.bev_view, model.cyl_view) if v is not None and v.resnet is not None]
    shapes = [repr(m) for m in _part_modules(model)[part]] + [repr(g) for g in (grids if part == "views" else [model.bev_grid])]
    env = ",".join(f"{k}={os.environ.get(k, '')}" for k in ISA_ENV)
    text = f"{info.name}|{info.isa}|{env}|{info.threads}|{info.torch}|{precision}|{'train' if training else 'infer'}|{part}|{shapes}|{cap}"
    return hashlib.sha1(text.encode()).hexdigest()


def _read_cache(path: Path) -> Dict[str, object]:
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _write_cache(path: Path, key: str, record: Dict[str, object]) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        data = _read_cache(path)
        data[key] = record
        write_atomic(path, json.dumps(data, indent=1, sort_keys=True))
    except OSError:
        pass  # an unwritable cache only means measuring again next time


def choose_plan(model: nn.Module, device: torch.device, precision: str, setting: str = "auto", *, training: bool = True,
                use_cache: bool = True, cap: int = PROBE_PIXELS, rounds: int = PROBE_ROUNDS,
                log: Optional[Callable[[str], None]] = None) -> KernelPlan:
    """The plan for ``model`` on ``device`` at a resolved ``precision``.

    Args:
        setting: ``auto`` (measured, cached per machine), ``native``, ``gemm`` or ``contiguous``
            (the same for every part; parts narrower than 16 channels keep the default layout on the CPU).
        training: choose for training (forward and backward) or for inference (forward only).
        log: called with a line when a part is measured.
    """
    if setting not in KERNEL_SETTINGS:
        raise MvfanError(f"train.kernels: expected one of {', '.join(KERNEL_SETTINGS)}, got {setting!r}")
    model = getattr(model, "module", model)
    device = torch.device(device)
    parts = _part_modules(model)
    if setting != "auto" or device.type != "cpu":
        rule = setting if setting != "auto" else "native"
        return KernelPlan({k: _fixed(rule, _channels_last_allowed(v, device)) for k, v in parts.items()},
                          "set" if setting != "auto" else "device")
    chosen: Dict[str, PartPlan] = {}
    timings: Dict[str, Dict[str, object]] = {}
    sources = set()
    path = cache_path()
    cached = _read_cache(path) if use_cache else {}
    for part, modules in parts.items():
        candidates = _candidates(_channels_last_allowed(modules, device), training)  # on the CPU
        key = _cache_key(model, part, precision, device, training, cap)
        record = cached.get(key)
        if (isinstance(record, dict) and isinstance(record.get("choice"), str) and record["choice"] in candidates
                and isinstance(record.get("timings_ms", {}), dict)):  # anything else is measured again
            chosen[part], timings[part] = candidates[record["choice"]], dict(record.get("timings_ms", {}))
            sources.add("cached")
            continue
        if log is not None:
            log(f"measuring the kernels of the {part} ({', '.join(candidates)}; {precision}, "
                f"{'training' if training else 'inference'})")
        ms, warm = _measure(model, part, candidates, precision, device, training, cap, rounds)
        best = _best(ms, candidates)
        timings[part] = {k: round(ms[k], 2) if k in ms else f"> {round(warm[k] / PRUNE_FACTOR, 2)} (warm-up {round(warm[k], 2)})"
                         for k in candidates}
        chosen[part] = candidates[best]
        sources.add("measured")
        if use_cache:
            _write_cache(path, key, {"choice": best, "timings_ms": timings[part], "measured": time.strftime("%Y-%m-%d %H:%M")})
    source = "measured" if "measured" in sources else "cached" if sources else "set"
    return KernelPlan(chosen, source, timings)
