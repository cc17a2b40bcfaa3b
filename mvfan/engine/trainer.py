"""The training loop: the paper's recipe, exact resume, data parallelism, validation, best checkpoint.

A run lives in one folder::

    RUN_DIR/config.yaml            the resolved config (loads back unchanged)
    RUN_DIR/runtime.json           the precision and kernel plan the run uses, and the machines it ran on
    RUN_DIR/checkpoints/last.pt    everything needed to continue (written atomically)
    RUN_DIR/checkpoints/best.pt    model + config of the best validation so far
    RUN_DIR/metrics.jsonl          training and validation records (engine/logging.py)
    RUN_DIR/tensorboard/           the same as TensorBoard event files
    RUN_DIR/eval/step_NNNNNN.json  each validation's figures (the evaluation JSON layout)

Every random choice is a function of ``train.seed``: the initial weights, the frame order of each
epoch (engine/sampler.py) and the augmentations (seeded per frame and epoch by the dataset). A
run resumed from ``last.pt`` therefore ends with the parameters of an uninterrupted one.

Before training, every frame of both splits is read once (data/inspect.py ``check_split``): frames
that cannot be used stop the run with one summary, or are left out with ``train.skip_bad_frames``.
A step whose loss or gradient is not finite changes nothing (no update, BatchNorm statistics put
back) and is counted; ``train.max_nonfinite_steps`` of them in a row stop the run, saved.

This module holds the loop and decides when to validate and save; validating is engine/validation.py,
what the run folder and its checkpoints hold and resuming from them engine/run_state.py.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import torch
from tqdm import tqdm

from mvfan.config import Config, dump_config
from mvfan.data.collate import collate
from mvfan.data.dataset import collect_split_problems
from mvfan.data.gt_sampling import GtSampling
from mvfan.data.statistics import feature_statistics
from mvfan.datasets import DATASETS
from mvfan.datasets.build import build_checked_dataset, build_dataset
from mvfan.engine import run_state
from mvfan.engine.diagnostics import AttentionProbe, ParameterSnapshot, attention_modules, part_grad_norms
from mvfan.engine.distributed import DistContext, all_gather_objects, mean_over_ranks, setup, teardown
from mvfan.engine.kernels import KernelPlan, apply_plan, choose_plan
from mvfan.engine.logging import MetricsLogger
from mvfan.engine.machine import describe
from mvfan.engine.precision import autocast, check_precision, make_grad_scaler, resolve_precision
from mvfan.engine.runtime import NonFiniteSteps, StopFlag, deterministic_on_cpu, init_loader_worker, kill_point, snapshot_batchnorm
from mvfan.engine.sampler import TrainBatchSampler, steps_per_epoch
from mvfan.engine.validation import Validator, precise_bn
from mvfan.errors import MvfanError
from mvfan.eval.protocol import ProtocolResult
from mvfan.io import write_output
from mvfan.model import build_model
from mvfan.reliability import Interrupted

__all__ = ["NonFiniteStepsError", "RunOptions", "TrainSummary", "Trainer", "train"]

# beta2 of each train.optimizer (beta1 is cycled by the one-cycle schedule).
ADAM_BETA2 = {"adamw": 0.999, "adam_onecycle": 0.99}


class NonFiniteStepsError(MvfanError):
    """Too many optimizer steps in a row had a non-finite loss or gradient (``train.max_nonfinite_steps``)."""


@dataclass(frozen=True)
class RunOptions:
    """How a run is executed; none of these change its results.

    Attributes:
        data_root: dataset root (overrides ``data.root``).
        device: ``cpu``, ``cuda``, ``cuda:N``, ``mps``; None picks CUDA when present.
        num_workers: DataLoader workers (overrides ``train.num_workers``).
        validate: validate during and after training (False: never, no best.pt).
        progress: show the progress bar (rank 0).
    """

    data_root: Optional[str] = None
    device: Optional[str] = None
    num_workers: Optional[int] = None
    validate: bool = True
    progress: bool = True


@dataclass
class TrainSummary:
    run_dir: Path
    steps: int
    total_steps: int
    best: Optional[Dict[str, Any]]
    final: Optional[ProtocolResult]
    wall_s: float
    skipped_steps: int
    interrupted: bool = False
    is_main: bool = True
    stop_signal: int = 0  # the signal that stopped an interrupted run (SIGINT, SIGTERM)


class Trainer:
    """One training run (a fresh one, or one resumed from its ``last.pt``)."""

    def __init__(self, cfg: Config, run_dir: Path, options: RunOptions, ctx: DistContext,
                 resume_state: Optional[Dict[str, Any]] = None) -> None:
        self.cfg, self.run_dir, self.options, self.ctx = cfg, run_dir, options, ctx
        t = cfg.train
        self.device = ctx.device
        self.precision, self.precision_reason = self._precision(resume_state)
        check_precision(self.precision, self.device)
        self.train_ds, self.val_ds = self._checked_datasets(options.data_root or cfg.data.root)
        if resume_state is None and cfg.data.feature_norm_from_train:
            self.cfg = cfg = self._measured_feature_norm(cfg)
        self.num_workers = t.num_workers if options.num_workers is None else options.num_workers
        self.micro = t.micro_batch_size or t.batch_size // ctx.world_size
        self.steps_per_epoch = steps_per_epoch(len(self.train_ds), t.batch_size)
        if self.steps_per_epoch == 0:
            raise MvfanError(f"split {cfg.data.train_split!r} has {len(self.train_ds)} frames, fewer than train.batch_size "
                             f"{t.batch_size}: lower the batch size (--set train.batch_size=N)")
        # Fails now, not after loading the model, when the batch does not split over the processes.
        TrainBatchSampler(len(self.train_ds), t.batch_size, self.micro, seed=t.seed, epoch=0, world_size=ctx.world_size)
        planned = t.epochs * self.steps_per_epoch
        self.total_steps = min(planned, t.max_steps) if t.max_steps else planned
        self.best_metric = t.best_metric or DATASETS[cfg.data.dataset].headline_metric

        torch.manual_seed(t.seed)
        model = build_model(cfg).to(self.device)
        # The layout and kernels of the 2D networks, measured for this machine (weights are stored in
        # that layout, so AdamW's state and DDP's gradient buckets follow).
        self.kernel_plan = self._kernel_plan(model, resume_state)
        apply_plan(model, self.kernel_plan)
        self.model = model
        # OpenPCDet's adam_onecycle is Adam with the weight decay applied to the weights directly
        # (w -= lr * wd * w, every parameter): AdamW's update, with its own beta2.
        beta2 = ADAM_BETA2[t.optimizer]
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=t.lr / t.div_factor, weight_decay=t.weight_decay,
                                           betas=(t.momentum_range[1], beta2))
        self.scheduler = torch.optim.lr_scheduler.OneCycleLR(
            self.optimizer, max_lr=t.lr, total_steps=self.total_steps, pct_start=t.pct_start, div_factor=t.div_factor,
            final_div_factor=t.final_div_factor, base_momentum=t.momentum_range[0], max_momentum=t.momentum_range[1],
        )
        self.scaler = make_grad_scaler(self.precision, self.device)
        self.step = self.epoch = self.step_in_epoch = self.saved_step = 0
        self.nonfinite = NonFiniteSteps(t.max_nonfinite_steps)
        self.best: Optional[Dict[str, Any]] = None
        self.elapsed_before = 0.0
        self.pending_validation = False  # saved just before a validation that has not finished
        self.part_stats: Dict[str, Dict[str, float]] = {}
        if resume_state is not None:
            self._restore(resume_state)
        self.ddp = self._wrap(model)
        self.validator = None if self.val_ds is None else Validator(
            self.val_ds, run_dir, ctx, metric=self.best_metric, protocol=cfg.train.eval_protocol or None, batch_size=self.micro,
            num_workers=self.num_workers, precision=self.precision, kernels=self.kernel_plan,
            progress=options.progress and ctx.is_main)
        self.logger = MetricsLogger(run_dir, enabled=ctx.is_main, resume_step=self.step if resume_state is not None else None,
                                    drop_val_at=self.step if self.pending_validation else None)
        self.probe = self._attention_probe(options.data_root or cfg.data.root) if ctx.is_main else None
        self.stop: Optional[StopFlag] = None  # set while run() runs

    def _measured_feature_norm(self, cfg: Config) -> Config:
        """``cfg`` with ``data.feature_norm_from_train`` measured on the training split and moved into ``feature_norm``."""
        d = cfg.data
        stats = feature_statistics(self.train_ds, d.feature_norm_from_train, d.point_range_m,
                                   progress=self.options.progress and self.ctx.is_main and sys.stderr.isatty())
        if self.ctx.is_main:
            measured = ", ".join(f"{k} mean {m:g} std {v:g}" for k, (m, v) in stats.items())
            print(f"mvfan train: feature normalisation measured on split {d.train_split!r}: {measured}", file=sys.stderr)
        data = dataclasses.replace(d, feature_norm={**dict(d.feature_norm), **stats}, feature_norm_from_train=())
        cfg = dataclasses.replace(cfg, data=data)
        if self.ctx.is_main:
            write_output(self.run_dir / "config.yaml", dump_config(cfg), "the run's config")
        return cfg

    def _attention_probe(self, root: Optional[str]) -> Optional[AttentionProbe]:
        """The fixed frames of the attention diagnostics (the first of the training split, not augmented)."""
        n = min(self.cfg.train.diagnostics_frames, len(self.train_ds))
        if n == 0 or not attention_modules(self.model):
            return None
        # The split was checked already (its problems reported, or skipped): record them again instead of raising.
        with collect_split_problems():
            ds = build_dataset(self.cfg, self.cfg.data.train_split, train=False, root=root)
        ds.frame_ids = tuple(self.train_ds.frame_ids[:n])  # frames the check kept
        return AttentionProbe(collate([ds[i] for i in range(n)]), self.precision, self.device)

    # ------------------------------------------------------------------ precision and kernels

    def _precision(self, resume_state: Optional[Dict[str, Any]]):
        """The run's precision: a resumed run keeps the one it started with (its results depend on it)."""
        saved = (resume_state or {}).get("runtime", {})
        if saved.get("precision") and saved.get("device_type") == self.device.type:
            resolve_precision(saved["precision"], self.device, what="train.precision", warn=self.ctx.is_main)
            reason = saved.get("precision_reason", "chosen")
            suffix = " when the run started"  # a run resumed twice says it once
            return saved["precision"], reason if reason.endswith(suffix) else reason + suffix
        return resolve_precision(self.cfg.train.precision, self.device, what="train.precision", warn=self.ctx.is_main)

    def _kernel_plan(self, model: torch.nn.Module, resume_state: Optional[Dict[str, Any]]) -> KernelPlan:
        """The kernel plan: a resumed run's own, else chosen here (measured by rank 0, shared with the others)."""
        saved = (resume_state or {}).get("runtime", {})
        if saved.get("kernels") and saved.get("device_type") == self.device.type:
            return KernelPlan.from_dict(saved["kernels"], source="kept from the run's start")
        plan = None
        if self.ctx.is_main:
            plan = choose_plan(model, self.device, self.precision, self.cfg.train.kernels, training=True,
                               log=lambda line: print(f"mvfan train: {line}", file=sys.stderr, flush=True))
        if self.ctx.distributed:
            plan = all_gather_objects(plan, self.ctx)[0]
        return plan

    def runtime_record(self) -> Dict[str, Any]:
        """What runtime.json and the checkpoints hold about how the run computes."""
        return {"precision": self.precision, "precision_reason": self.precision_reason, "kernels": self.kernel_plan.as_dict(),
                "device_type": self.device.type}

    def announce(self) -> None:
        """Print the machine, precision and kernels once, and record them in RUN_DIR/runtime.json."""
        if not self.ctx.is_main:
            return
        machine = describe(self.device)
        print(f"mvfan train: {machine.line()}\nmvfan train: precision {self.precision} ({self.precision_reason}); "
              f"kernels: {self.kernel_plan.describe()}", file=sys.stderr, flush=True)
        run_state.record_session(self.run_dir, self.runtime_record(), self.step, machine.as_dict())

    # ------------------------------------------------------------------ state

    def _checked_datasets(self, root: Optional[str]):
        """The train and val datasets after the start-up check (errors raised or, when asked, skipped; warnings printed)."""
        t, ctx = self.cfg.train, self.ctx
        progress = self.options.progress and ctx.is_main and sys.stderr.isatty()
        splits = [(self.cfg.data.train_split, True)] + ([(self.cfg.data.val_split, False)] if self.options.validate else [])
        built = [build_checked_dataset(self.cfg, split, train=train, root=root, seed=t.seed if train else 0,
                                       skip_bad_frames=t.skip_bad_frames, progress=progress) for split, train in splits]
        self.dropped_frames = {kind: sorted({f for f, _ in check.duplicates} | set(check.bad_frames))
                               for kind, (_, check) in zip(("train", "val"), built)}
        for ds, check in built:
            lines = [check.format_skipped() if check.has_errors else None, check.format_warnings()]
            sampling = [t for t in getattr(ds.transforms, "transforms", ()) if isinstance(t, GtSampling)]
            lines += [f"ground-truth sampling from {s.database.summary()} of split {check.split!r}, "
                      f"up to {s.num_per_scene} a frame" for s in sampling]
            for line in filter(None, lines if ctx.is_main else []):
                print(f"mvfan train: {line}", file=sys.stderr)
            if len(ds) == 0:
                raise MvfanError(f"split {check.split!r} ({check.split_file}): no usable frame left")
        return built[0][0], (built[1][0] if len(built) > 1 else None)

    def _wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        if not self.ctx.distributed:
            return model
        device_ids = [self.device.index] if self.device.type == "cuda" else None
        return torch.nn.parallel.DistributedDataParallel(model, device_ids=device_ids)

    def _restore(self, state: Dict[str, Any]) -> None:
        """Continue from last.pt's ``state`` (engine/run_state.py checks that it belongs to this run)."""
        position = run_state.restore(state, self.model, self.optimizer, self.scheduler, self.scaler, self.nonfinite,
                                     total_steps=self.total_steps, dropped_frames=self.dropped_frames)
        self.step, self.epoch, self.step_in_epoch = position.step, position.epoch, position.step_in_epoch
        self.saved_step = self.step
        self.best, self.elapsed_before = position.best, position.elapsed_s
        self.pending_validation = position.pending_validation

    def _state(self, full: bool, elapsed: float) -> Dict[str, Any]:
        """The checkpoint state now: best.pt's, or (``full``) last.pt's with the optimizer, schedule and RNG."""
        position = run_state.Position(self.step, self.epoch, self.step_in_epoch, self.best, elapsed, self.pending_validation)
        state = run_state.checkpoint_state(self.cfg, self.model, position, total_steps=self.total_steps,
                                           validate=self.options.validate, dropped_frames=self.dropped_frames,
                                           runtime=self.runtime_record())
        if full:
            run_state.with_training_state(state, self.optimizer, self.scheduler, self.scaler, self.nonfinite)
        return state

    def save_last(self, elapsed: float) -> None:
        """Write last.pt (rank 0), unless the model holds non-finite values: then the previous last.pt (a good state) stays."""
        if not self.ctx.is_main:
            return
        if run_state.save_last(self.run_dir, self.model, lambda: self._state(True, elapsed), self.step, self.saved_step):
            self.saved_step = self.step

    # ------------------------------------------------------------------ steps

    def _loader(self, epoch: int, start_step: int, whole_batches: bool = False) -> torch.utils.data.DataLoader:
        """This rank's micro-batches from ``start_step`` of ``epoch`` (``whole_batches``: every rank's, in order)."""
        t = self.cfg.train
        self.train_ds.set_epoch(epoch)
        rank, world = (0, 1) if whole_batches else (self.ctx.rank, self.ctx.world_size)
        sampler = TrainBatchSampler(len(self.train_ds), t.batch_size, self.micro, seed=t.seed, epoch=epoch,
                                    rank=rank, world_size=world, start_step=start_step)
        return torch.utils.data.DataLoader(self.train_ds, batch_sampler=sampler, collate_fn=collate,
                                           num_workers=self.num_workers, pin_memory=self.device.type == "cuda",
                                           worker_init_fn=init_loader_worker if self.num_workers else None)

    def train_step(self, micro_batches: List[Any], diagnose: bool = False) -> Dict[str, float]:
        """One optimizer step over this rank's micro-batches; returns the losses averaged over ranks.

        ``diagnose``: also measure each part's gradient norm and update ratio (into ``self.part_stats``).
        """
        t = self.cfg.train
        inner = self.model
        self.ddp.train()
        self.optimizer.zero_grad(set_to_none=True)
        restore_batchnorm = snapshot_batchnorm(inner)
        n = len(micro_batches)
        sums: Dict[str, float] = {}
        for j, batch in enumerate(micro_batches):
            batch = batch.to(self.device)
            sync = nullcontext() if not self.ctx.distributed or j == n - 1 else self.ddp.no_sync()
            with sync:
                with autocast(self.precision, self.device):
                    output = self.ddp(batch.points)
                losses = inner.loss(output, batch)
                scaled = losses.total / n
                (self.scaler.scale(scaled) if self.scaler is not None else scaled).backward()
            for key, value in losses.as_dict().items():
                sums[key] = sums.get(key, 0.0) + value / n
        kill_point("step")
        if self.scaler is not None:
            self.scaler.unscale_(self.optimizer)
        params = [p for p in inner.parameters() if p.grad is not None]
        grad_norms = part_grad_norms(inner) if diagnose and self.ctx.is_main else None
        snapshot = ParameterSnapshot(inner) if grad_norms is not None else None
        max_norm = t.grad_clip_norm if t.grad_clip_norm > 0 else float("inf")
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, max_norm)) if params else 0.0
        loss_finite = all(math.isfinite(v) for v in sums.values())
        # One decision for all ranks: DDP's gradients agree, but each rank's losses are its own.
        finite = mean_over_ranks({"finite": float(loss_finite and math.isfinite(grad_norm))}, self.ctx)["finite"] == 1.0
        if not finite:
            restore_batchnorm()
        elif self.scaler is not None:
            self.scaler.step(self.optimizer)  # the gradients are finite: it steps (it skips only what was caught above)
        else:
            self.optimizer.step()
        if self.scaler is not None:
            self.scaler.update()  # after an fp16 overflow it lowers its scale, as when it skips the step itself
        self.nonfinite.record(finite)
        if snapshot is not None:
            ratios = snapshot.update_ratios()
            self.part_stats = {part: {"grad_norm": grad_norms.get(part, 0.0), "update_ratio": ratios.get(part, 0.0)}
                               for part in sorted(set(grad_norms) | set(ratios))}
        if not finite and self.ctx.is_main:
            self._warn_nonfinite(sums, loss_finite, grad_norm)
        self.scheduler.step()
        stats = {f"loss_{k}": v for k, v in sums.items()}
        stats["grad_norm"] = grad_norm if math.isfinite(grad_norm) else -1.0
        return stats

    def _warn_nonfinite(self, losses: Dict[str, float], loss_finite: bool, grad_norm: float) -> None:
        if not loss_finite:
            what = "loss " + ", ".join(f"{k} {v}" for k, v in losses.items() if not math.isfinite(v))
        elif not math.isfinite(grad_norm):
            what = f"gradient norm {grad_norm}" + (" (fp16 overflow: the gradient scaler lowers its scale)" if self.scaler else "")
        else:
            what = "loss or gradient on another rank"
        limit = self.cfg.train.max_nonfinite_steps
        tqdm.write(f"mvfan train: step {self.step + 1}: non-finite {what}; the update is skipped ({self.nonfinite.total} "
                   f"skipped so far, {self.nonfinite.streak} in a row{f'; the run stops at {limit}' if limit else ''})",
                   file=sys.stderr)

    def _record(self, stats: Dict[str, float], frames_per_s: float, elapsed: float) -> Dict[str, Any]:
        # A skipped step's non-finite losses are written as null (JSON has no NaN).
        loss = {k[len("loss_"):]: v if math.isfinite(v) else None for k, v in stats.items() if k.startswith("loss_")}
        return {"kind": "train", "step": self.step, "epoch": self.epoch, "lr": self.scheduler.get_last_lr()[0],
                "loss": loss, "grad_norm": stats["grad_norm"], "skipped_steps": self.nonfinite.total,
                "frames_per_s": frames_per_s, "time_s": round(elapsed, 3)}

    def _log_diagnostics(self, elapsed: float) -> None:
        """The diagnostics record of this step (rank 0): parts' gradients and updates, the attention probe."""
        if not self.ctx.is_main:
            return
        record: Dict[str, Any] = {"kind": "diag", "step": self.step, "epoch": self.epoch, "parts": self.part_stats}
        if self.probe is not None:
            record.update(self.probe.measure(self.model))
        record["time_s"] = round(elapsed, 3)
        self.logger.log(record)

    # ------------------------------------------------------------------ validation

    def precise_bn(self) -> None:
        """Recompute BatchNorm statistics over the first training micro-batches of this epoch.

        Every rank uses the same micro-batches (those a single process would see), so the statistics
        agree across ranks and with a single-process run.
        """
        precise_bn(self.model, lambda: self._loader(self.epoch, 0, whole_batches=True), self.cfg.train.precise_bn_batches,
                   self.precision, self.device)

    def validate(self, elapsed: Callable[[], float]) -> Optional[ProtocolResult]:
        """Recompute BN statistics, predict the val split (each rank its share), score it on rank 0; ``elapsed()`` is the run's time."""
        if self.validator is None:
            return None
        self.precise_bn()
        done = self.validator(self.model, self.step, self.epoch, self.best)
        if done is None:
            return None
        self.best = done.best
        if done.improved:
            run_state.save_best(self.run_dir, self._state(False, elapsed()), done.result.metrics)
        self.logger.log({"kind": "val", "step": self.step, "epoch": self.epoch, "split": self.cfg.data.val_split,
                         "protocol": done.result.protocol, "headline": self.best_metric, "value": done.value,
                         "metrics": done.result.metrics, "time_s": round(elapsed(), 3)})
        tqdm.write(f"mvfan train: step {self.step}: {self.cfg.data.val_split} {self.best_metric} = {done.value:.2f} "
                   f"(best {self.best['value']:.2f} at step {self.best['step']})")
        return done.result

    def checkpointed_validation(self, elapsed: Callable[[], float]) -> Optional[ProtocolResult]:
        """Save, validate, save again: a crash or kill during validation loses no training, and
        ``--resume`` runs the interrupted validation first (the saved state marks it pending)."""
        if self.val_ds is None:
            self.save_last(elapsed())
            return None
        self.pending_validation = True
        self.save_last(elapsed())
        # A signal ends the validation at once: last.pt, just saved, marks it pending and --resume repeats it.
        with self.stop.abortable() if self.stop is not None else nullcontext():
            result = self.validate(elapsed)
        self.pending_validation = False
        self.save_last(elapsed())
        return result

    # ------------------------------------------------------------------ the loop

    def run(self) -> TrainSummary:
        t = self.cfg.train
        if self.step >= self.total_steps and not self.pending_validation:
            if self.ctx.is_main:
                print(f"mvfan train: {self.run_dir} finished all {self.total_steps} steps already; nothing to resume")
            return TrainSummary(self.run_dir, self.step, self.total_steps, self.best, None, self.elapsed_before, self.nonfinite.total,
                                is_main=self.ctx.is_main)
        self.announce()
        start = time.perf_counter()
        elapsed = lambda: self.elapsed_before + time.perf_counter() - start  # noqa: E731
        final: Optional[ProtocolResult] = None
        validated_at = -1
        bar = tqdm(total=self.total_steps, initial=self.step, desc="train", unit="step", dynamic_ncols=True,
                   disable=not (self.options.progress and self.ctx.is_main))
        interrupted = False
        aborted: Optional[Interrupted] = None  # a signal that ended a validation, or a second one
        failed = True
        with StopFlag() as stop:
            self.stop = stop
            try:
                if self.pending_validation:  # the run stopped inside this validation: run it first
                    final = self.checkpointed_validation(elapsed)
                    validated_at = self.step
                while self.step < self.total_steps and not interrupted:
                    loader = iter(self._loader(self.epoch, self.step_in_epoch))
                    n_micro = t.batch_size // self.ctx.world_size // self.micro
                    while self.step_in_epoch < self.steps_per_epoch and self.step < self.total_steps:
                        # A signal that came during a checkpoint write or a validation's bookkeeping: stop before the
                        # next step (with several processes the flag is only acted on once reduced, below).
                        if stop.requested and not self.ctx.distributed:
                            interrupted = True
                            break
                        tick = time.perf_counter()
                        log_now = (self.step + 1) % t.log_every_steps == 0 or self.step + 1 == self.total_steps
                        stats = self.train_step([next(loader) for _ in range(n_micro)], diagnose=log_now)
                        stats["stop"] = float(stop.requested)
                        stats = mean_over_ranks(stats, self.ctx)
                        self.step += 1
                        self.step_in_epoch += 1
                        fps = t.batch_size / max(time.perf_counter() - tick, 1e-9)
                        if log_now:
                            self.logger.log(self._record(stats, fps, elapsed()))
                            self._log_diagnostics(elapsed())
                        skipped = {"skipped": self.nonfinite.total} if self.nonfinite.total else {}
                        bar.set_postfix(loss=f"{stats['loss_total']:.3f}", lr=f"{self.scheduler.get_last_lr()[0]:.2e}",
                                        epoch=self.epoch + 1, **skipped, refresh=False)
                        bar.update(1)
                        if self.nonfinite.exhausted:
                            self._stop_nonfinite(elapsed())
                        if stats["stop"] > 0:
                            interrupted = True
                            break
                        if t.checkpoint_every_steps and self.step % t.checkpoint_every_steps == 0:
                            self.save_last(elapsed())
                    if interrupted:
                        break
                    if self.step_in_epoch == self.steps_per_epoch:
                        self.epoch += 1
                        self.step_in_epoch = 0
                        due = t.eval_every_epochs and self.epoch % t.eval_every_epochs == 0
                        if due and self.step < self.total_steps:
                            final = self.checkpointed_validation(elapsed)
                            validated_at = self.step
                            continue
                    self.save_last(elapsed())
                if not interrupted and validated_at != self.step:
                    final = self.checkpointed_validation(elapsed)
                else:
                    self.save_last(elapsed())
                failed = False
            except Interrupted as err:  # nothing is saved now: last.pt holds what the message says
                aborted, interrupted, failed = err, True, False
            finally:
                bar.close()
                self.logger.close(quiet=failed)
        if interrupted and self.ctx.is_main:
            print(self._stop_message(aborted))
        return TrainSummary(self.run_dir, self.step, self.total_steps, self.best, final, elapsed(), self.nonfinite.total, interrupted,
                            is_main=self.ctx.is_main, stop_signal=stop.signum if interrupted else 0)

    def _stop_message(self, aborted: Optional[Interrupted]) -> str:
        """What a stopped run kept and how to continue it."""
        resume = f"`mvfan train --resume {self.run_dir}`"
        if aborted is None:
            return (f"mvfan train: stopped at step {self.step} of {self.total_steps}; the checkpoint is saved: "
                    f"{resume} continues the run")
        last = self.run_dir / "checkpoints" / "last.pt"
        if not last.is_file():
            return (f"mvfan train: stopped by {aborted.name} at step {self.step} of {self.total_steps}, before the first "
                    f"checkpoint; nothing to resume: the same command starts the run afresh")
        if self.pending_validation and self.saved_step == self.step:
            return (f"mvfan train: stopped by {aborted.name} during the validation at step {self.step} of {self.total_steps}; "
                    f"{last} holds step {self.step}, saved before it: {resume} repeats the validation and continues the run")
        return (f"mvfan train: stopped by a second {aborted.name} at step {self.step} of {self.total_steps}; {last} holds step "
                f"{self.saved_step}: {resume} continues from there")

    def _stop_nonfinite(self, elapsed: float) -> None:
        """Save (skipped steps changed no parameter, so this is the last good state) and stop the run."""
        self.save_last(elapsed)
        n = self.nonfinite.streak
        raise NonFiniteStepsError(
            f"step {self.step}: {n} optimizer steps in a row had a non-finite loss or gradient (train.max_nonfinite_steps "
            f"= {self.cfg.train.max_nonfinite_steps}); the run stops. {self.run_dir / 'checkpoints' / 'last.pt'} holds step "
            f"{self.saved_step} with finite parameters (the last update was at step {self.step - n}); `mvfan train --resume "
            f"{self.run_dir}` continues from it and goes on counting. Usual causes: a frame that breaks the model, too high "
            "a train.lr, fp16 overflow (train.precision=bf16 or fp32)")


def train(cfg: Optional[Config], run_dir: Path, options: RunOptions = RunOptions(), *, resume: bool = False,
          overwrite: bool = False) -> TrainSummary:
    """Train ``cfg`` into ``run_dir``, or (``resume=True``) continue the run saved there.

    Under ``torchrun`` each process calls this; rank 0 logs and writes files. A signal during the
    training loop stops it at a step boundary, saved (the summary says so); one before the loop
    (start-up: data check, kernel measurements) raises :class:`mvfan.reliability.Interrupted`.
    """
    run_dir = Path(run_dir)
    ctx = setup(options.device)
    try:
        return _train(cfg, run_dir, options, ctx, resume, overwrite)
    except Interrupted as err:  # before the loop: nothing saved by this process
        if resume:
            err.note(f"{run_dir / 'checkpoints' / 'last.pt'} is unchanged: `mvfan train --resume {run_dir}` continues the run")
        else:
            err.note("the run stopped before its first checkpoint: the same command starts it afresh")
        raise
    finally:
        teardown(ctx)


def _train(cfg: Optional[Config], run_dir: Path, options: RunOptions, ctx: DistContext, resume: bool,
           overwrite: bool) -> TrainSummary:
    state = None
    if resume:
        state, cfg = run_state.load_for_resume(run_dir, ctx.is_main)
        # A run started with --no-val stays without validation when resumed.
        options = dataclasses.replace(options, validate=options.validate and bool(state.get("validate", True)))
    elif ctx.is_main:
        run_state.prepare_run_dir(run_dir, overwrite)
    if cfg is None or cfg.model is None:
        raise MvfanError("the config has no model section; use a model config such as vod_mvfan (`mvfan configs` lists them)")
    if options.data_root:
        # The stored config names the data it was trained on, so predict / evaluate need no --data-root.
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=str(Path(options.data_root).resolve())))
    if ctx.is_main:
        write_output(run_dir / "config.yaml", dump_config(cfg), "the run's config")
    with deterministic_on_cpu(ctx.device):
        return Trainer(cfg, run_dir, options, ctx, resume_state=state).run()
