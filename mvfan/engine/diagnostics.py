"""Training diagnostics: the attention maps' saturation and each part's gradient and update sizes.

What a user needs to see when an attention model misbehaves (docs/training.md, "Diagnostics"). Every
``train.log_every_steps`` the trainer writes one ``{"kind": "diag", ...}`` record to metrics.jsonl
(and TensorBoard, ``diag/attention/pm/logit_q99`` ...):

* ``attention``, for each map (``pm``: the Positional Map; ``fa0``, ``fa1``, ...: the radar assisted
  blocks), measured on a fixed probe set (the first ``train.diagnostics_frames`` frames of the
  training split, not augmented): the logit quantiles ``logit_q01``, ``logit_q50``, ``logit_q99``;
  ``above_099`` and ``below_001``, the share of sigmoid weights above 0.99 and below 0.01;
  ``effective_share``, the median over rows of the effective number of points ``1 / sum_j w_ij^2``
  of the row-normalised weights, as a share of the frame's points (1: uniform, 1/n: one point);
  ``argmax_changed``, the share of rows whose largest weight moved to another point since the last
  record (null the first time); and the cosine form's ``temperature``.
* ``pm_gamma``: the Positional Map's residual gain, with ``model.pm_residual``.
* ``parts``, for each part (``views``, ``pm``, ``fa``, ``backbone``, ``head``): ``grad_norm``, the
  gradient norm of its parameters before clipping, and ``update_ratio``, ``|w_after - w_before| /
  |w_before|`` over the optimizer step.

The probe runs the training-mode forward (batch statistics, as the step sees it) without gradients,
under the run's precision, and puts back the BatchNorm statistics and the random state afterwards:
a run's weights and losses are the same with and without it (tests/test_diagnostics.py).
"""

from __future__ import annotations

import contextlib
import re
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor, nn

from mvfan.model.attention import AttentionLogits, AttentionRecord
from mvfan.structures import Batch

__all__ = ["PARTS", "AttentionProbe", "ParameterSnapshot", "attention_statistics", "attention_maps", "part_grad_norms", "part_of"]

# Top-level module of the detector -> the part it belongs to.
PARTS = {"bev_view": "views", "cyl_view": "views", "pos_map": "pm", "radar_backbone": "fa", "backbone": "backbone", "head": "head"}


def part_of(name: str) -> str:
    """The part of a parameter of the detector (``"other"`` for anything outside the five)."""
    return PARTS.get(name.split(".", 1)[0], "other")


def _parts(model: nn.Module) -> Dict[str, List[Tuple[str, nn.Parameter]]]:
    groups: Dict[str, List[Tuple[str, nn.Parameter]]] = {}
    for name, p in model.named_parameters():
        groups.setdefault(part_of(name), []).append((name, p))
    return groups


def part_grad_norms(model: nn.Module) -> Dict[str, float]:
    """L2 norm of each part's gradients (parameters without a gradient count as 0)."""
    out: Dict[str, float] = {}
    for part, params in _parts(model).items():
        grads = [p.grad.detach().float() for _, p in params if p.grad is not None]
        out[part] = float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))) if grads else 0.0
    return out


class ParameterSnapshot:
    """The parameters before an optimizer step; :meth:`update_ratios` compares them with after it."""

    def __init__(self, model: nn.Module) -> None:
        self.model = model
        with torch.no_grad():
            self.before = {name: p.detach().clone() for name, p in model.named_parameters()}

    def update_ratios(self) -> Dict[str, float]:
        """``|w_after - w_before| / |w_before|`` of each part (0 for a part whose weights are all 0)."""
        out: Dict[str, float] = {}
        with torch.no_grad():
            for part, params in _parts(self.model).items():
                delta = sum(float((p.detach().float() - self.before[n].float()).square().sum()) for n, p in params)
                norm = sum(float(self.before[n].float().square().sum()) for n, _ in params)
                out[part] = (delta ** 0.5) / (norm ** 0.5) if norm > 0 else 0.0
        return out


def attention_modules(model: nn.Module) -> Dict[str, AttentionLogits]:
    """``{"pm": ..., "fa0": ..., "fa1": ...}``: the attention maps of a detector (or of a wrapper holding one)."""
    out: Dict[str, AttentionLogits] = {}
    for name, module in model.named_modules():
        if isinstance(module, AttentionLogits):
            block = re.search(r"radar_backbone\.blocks\.(\d+)\.logits$", name)
            if name.endswith("pos_map.logits"):
                out["pm"] = module
            elif block:
                out[f"fa{block.group(1)}"] = module
            else:
                out[name] = module
    return out


@contextlib.contextmanager
def recording(model: nn.Module) -> Iterator[Dict[str, List[AttentionRecord]]]:
    """Within the block every attention map of ``model`` appends what it saw to the yielded lists."""
    modules = attention_modules(model)
    records: Dict[str, List[AttentionRecord]] = {name: [] for name in modules}
    for name, module in modules.items():
        module.probe = records[name]
    try:
        yield records
    finally:
        for module in modules.values():
            module.probe = None


def attention_maps(record: AttentionRecord) -> Iterator[Tuple[Tensor, Tensor]]:
    """Per frame ``(logits, weights)``: the (n, n) float32 logits and row-normalised sigmoid weights."""
    bounds = record.offsets.tolist()
    for b in range(len(bounds) - 1):
        lo, hi = bounds[b], bounds[b + 1]
        if hi <= lo:
            continue
        x = (record.query[lo:hi] @ record.key[lo:hi].T) * record.scale  # (n, n)
        s = torch.nn.functional.logsigmoid(x)
        w = torch.exp(s - s.amax(dim=1, keepdim=True))
        yield x, w / w.sum(dim=1, keepdim=True)


def attention_statistics(records: Sequence[AttentionRecord], previous_argmax: Optional[Tensor] = None,
                         max_quantile_samples: int = 4_000_000) -> Tuple[Dict[str, Any], Tensor]:
    """The statistics of the module docstring over every frame of ``records``; also the rows' argmax.

    ``previous_argmax``: the argmax of the same rows at the last record (same probe frames), for
    ``argmax_changed``; None (or rows of another count) gives null.
    """
    logits, above, below, effective, argmax = [], 0, 0, [], []
    total = 0
    for record in records:
        for x, w in attention_maps(record):
            n = x.shape[0]
            sig = torch.sigmoid(x)
            above += int((sig > 0.99).sum())
            below += int((sig < 0.01).sum())
            total += x.numel()
            logits.append(x.flatten())
            effective.append((1.0 / w.double().square().sum(dim=1)) / n)  # (n,)
            argmax.append(w.argmax(dim=1))
    if total == 0:
        return {"rows": 0}, torch.zeros(0, dtype=torch.long)
    flat = torch.cat(logits)
    if flat.numel() > max_quantile_samples:  # evenly spaced entries: a deterministic sample
        flat = flat[torch.linspace(0, flat.numel() - 1, max_quantile_samples).long()]
    q01, q50, q99 = np.quantile(flat.double().numpy(), [0.01, 0.5, 0.99])
    rows = torch.cat(argmax)
    changed = None
    if previous_argmax is not None and previous_argmax.shape == rows.shape:
        changed = float((previous_argmax != rows).double().mean())
    stats: Dict[str, Any] = {
        "logit_q01": float(q01), "logit_q50": float(q50), "logit_q99": float(q99),
        "above_099": above / total, "below_001": below / total,
        "effective_share": float(torch.cat(effective).median()), "argmax_changed": changed, "rows": int(rows.numel()),
    }
    return stats, rows


class AttentionProbe:
    """The attention statistics of a model on fixed frames, with the argmax change since the last call.

    Args:
        batch: the probe frames (collated, not augmented).
        precision, device: the run's.
    """

    def __init__(self, batch: Batch, precision: str, device: torch.device) -> None:
        self.batch = batch.to(device)
        self.precision, self.device = precision, device
        self.previous: Dict[str, Tensor] = {}

    @torch.no_grad()
    def measure(self, model: nn.Module) -> Dict[str, Any]:
        """``{"attention": {map: stats}, "pm_gamma": g}`` (empty for a model without attention)."""
        from mvfan.engine.precision import autocast  # engine-level helper, imported here to keep this module light
        from mvfan.engine.runtime import snapshot_batchnorm

        if not attention_modules(model):
            return {}
        restore = snapshot_batchnorm(model)
        rng = torch.random.get_rng_state()
        cuda_rng = torch.cuda.get_rng_state_all() if self.device.type == "cuda" else None
        was_training = model.training
        model.train()
        try:
            with recording(model) as records, autocast(self.precision, self.device):
                model(self.batch.points)
        finally:
            restore()
            torch.random.set_rng_state(rng)
            if cuda_rng is not None:
                torch.cuda.set_rng_state_all(cuda_rng)
            model.train(was_training)
        out: Dict[str, Any] = {"attention": {}}
        modules = attention_modules(model)
        for name, recs in records.items():
            stats, rows = attention_statistics(recs, self.previous.get(name))
            self.previous[name] = rows
            if modules[name].mode == "cosine":
                stats["temperature"] = float(modules[name].temperature().detach())
            out["attention"][name] = stats
        gamma = getattr(getattr(model, "pos_map", None), "gamma", None)
        if gamma is not None:
            out["pm_gamma"] = float(gamma.detach())
        return out
