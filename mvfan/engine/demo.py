"""`mvfan demo`: simulate a VoD-format dataset, train MVFAN on it, evaluate, draw and report.

Everything lands in one folder (default ``runs/demo/``)::

    data/          the simulated dataset (VoD layout; ImageSets/train.txt and val.txt)
    run/           the training run (config, checkpoints, metrics.jsonl, tensorboard/)
    detections/    the val split's KITTI detection files (what the official devkit reads)
    figures/       bird's-eye-view PNGs of val frames: ground truth and predictions
    results.json   the VoD evaluation in the layout of docs/evaluation.md
    report.md      the table, timings and figures in one page
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

from mvfan.config import load_config
from mvfan.errors import MvfanError
from mvfan.io import write_output
from mvfan.reliability import Interrupted

__all__ = ["DemoOptions", "run_demo"]

DEMO_CONFIG = "demo"


@dataclass(frozen=True)
class DemoOptions:
    out: Path = Path("runs/demo")
    frames: int = 500
    max_steps: Optional[int] = None  # None: the demo config's train.max_steps
    seed: int = 0
    device: Optional[str] = None
    num_figures: int = 6
    score_threshold: float = 0.3
    progress: bool = True

    def replace(self, **changes) -> "DemoOptions":
        return dataclasses.replace(self, **changes)


def _prepare(out: Path) -> None:
    """The demo owns its folder: the parts it writes are replaced, anything else is left alone."""
    if out.exists() and not out.is_dir():
        raise MvfanError(f"--out {out}: exists and is not a folder")
    for name in ("data", "run", "detections", "figures"):
        shutil.rmtree(out / name, ignore_errors=True)
    # The last run's results go too: an interrupted demo must not leave them beside its new, partial data.
    for name in ("results.json", "report.md", "timings.json"):
        (out / name).unlink(missing_ok=True)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise MvfanError(f"--out {out}: cannot create it: {err.strerror or err}") from None


def run_demo(opts: DemoOptions) -> Path:
    """Run the whole demo; returns the report's path. Prints the evaluation table."""
    from mvfan.datasets.build import build_dataset
    from mvfan.datasets.evaluate import evaluate_detections
    from mvfan.engine.checkpoint import load_model
    from mvfan.engine.distributed import select_device
    from mvfan.engine.inference import predict_dataset, write_detection_files
    from mvfan.engine.machine import describe
    from mvfan.engine.precision import resolve_precision
    from mvfan.engine.trainer import RunOptions, train
    from mvfan.eval.report import format_result
    from mvfan.sim import write_dataset
    from mvfan.viz.figures import pick_frames, render_figures

    if opts.frames < 20:
        raise MvfanError(f"--frames: the demo needs at least 20 frames, got {opts.frames}")
    out = opts.out
    _prepare(out)
    timings = {}
    t0 = time.perf_counter()
    print(f"mvfan demo: simulating {opts.frames} VoD-format frames into {out / 'data'}")
    try:
        sim = write_dataset("vod", out / "data", opts.frames, seed=opts.seed, progress=opts.progress)
    except Interrupted as err:
        raise err.note(f"the simulated data in {out / 'data'} is incomplete (no split lists): `mvfan demo --out {out}` "
                       "starts the demo afresh")
    timings["simulate"] = time.perf_counter() - t0

    overrides = [f"train.seed={opts.seed}"] + ([f"train.max_steps={opts.max_steps}"] if opts.max_steps else [])
    cfg = load_config(DEMO_CONFIG, overrides)
    device = select_device(opts.device)
    precision, why = resolve_precision(cfg.train.precision, device, what="train.precision")
    t1 = time.perf_counter()
    print(f"mvfan demo: training the `{DEMO_CONFIG}` config (MVFAN at reduced size, {precision}: {why}) for "
          f"{cfg.train.max_steps} steps of {cfg.train.batch_size} frames")
    try:
        summary = train(cfg, out / "run", RunOptions(data_root=str(out / "data"), device=opts.device, progress=opts.progress),
                        overwrite=True)
    except Interrupted as err:  # before training's first step (its start-up check)
        raise err.note(f"`mvfan demo --out {out}` starts the demo afresh")
    timings["train"] = time.perf_counter() - t1
    if summary.interrupted:  # a signal stopped the training, saved: the demo ends here, it does not go on with that model
        last = out / "run" / "checkpoints" / "last.pt"
        kept = (f"{last} holds the training at step {summary.steps} of {summary.total_steps}: `mvfan train --resume "
                f"{out / 'run'}` continues it" if last.is_file() else "no checkpoint was written")
        raise Interrupted(summary.stop_signal or signal.SIGINT).note(
            f"the demo stopped during training; {kept}; `mvfan demo --out {out}` starts the demo afresh")

    t2 = time.perf_counter()
    try:
        model, cfg, _ = load_model(out / "run" / "checkpoints" / "last.pt", device)
        val = build_dataset(cfg, cfg.data.val_split, train=False, root=cfg.data.root)
        dets = predict_dataset(model, val, batch_size=cfg.train.batch_size, device=device, precision=precision,
                               progress=opts.progress, desc="predict")
        write_detection_files(val, dets, out / "detections")
        result = evaluate_detections(val, dets)
        result.write_json(out / "results.json")
        timings["evaluate"] = time.perf_counter() - t2

        t3 = time.perf_counter()
        by_id = {d.frame_id: d for d in dets}
        drawn = ((val[i], by_id[val.frame_ids[i]]) for i in pick_frames(val, [], opts.num_figures))
        figures = render_figures(cfg, drawn, out / "figures", score_threshold=opts.score_threshold)
    except Interrupted as err:
        raise err.note(f"the training finished ({out / 'run' / 'checkpoints' / 'last.pt'}); the evaluation, detections or "
                       f"figures are not complete: `mvfan demo --out {out}` runs the demo again")
    timings["figures"] = time.perf_counter() - t3
    timings["total"] = time.perf_counter() - t0

    table = format_result(result)
    print(table)
    report = _report(out, cfg, sim, summary, result, table, figures, timings, opts, precision, describe(device))
    print(f"mvfan demo: entire-area 3D mAP {result.metrics['entire_area']['mAP']['3d']['r11']:.2f} "
          f"(driving corridor {result.metrics['driving_corridor']['mAP']['3d']['r11']:.2f}) after "
          f"{timings['total']:.0f} s; report: {report}")
    return report


def _report(out: Path, cfg, sim, summary, result, table: str, figures: List[Path], timings: dict, opts: DemoOptions,
            precision: str, machine) -> Path:
    m = result.metrics
    lines = [
        "# mvfan demo",
        "",
        f"MVFAN at reduced size (config `{DEMO_CONFIG}`) trained on {sim.frames} "
        f"simulated View-of-Delft-format frames and evaluated with the official VoD protocol on the val split "
        f"({result.num_frames} frames).",
        "",
        f"* Entire annotated area, 3D mAP (AP|R11): **{m['entire_area']['mAP']['3d']['r11']:.2f}**",
        f"* Driving corridor, 3D mAP (AP|R11): **{m['driving_corridor']['mAP']['3d']['r11']:.2f}**",
        f"* Training: {summary.steps} steps of {cfg.train.batch_size} frames, {precision}, "
        f"{summary.wall_s:.0f} s on {machine.line()}",
        "* Wall time: " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()),
        "",
        "## Evaluation (AP|R11, AP|R40 in brackets, percent)",
        "",
        "```",
        table,
        "```",
        "",
        "## Figures",
        "",
        "Bird's-eye view, x forward (up), y left. Points coloured by compensated Doppler; ground truth Car green, "
        f"Pedestrian blue, Cyclist yellow; predictions with score >= {opts.score_threshold:g} red, dashed.",
        "",
    ]
    lines += [f"![{p.stem}](figures/{p.name})" for p in figures]
    lines += ["", "Files: `run/` (checkpoints, metrics.jsonl, tensorboard/), `detections/` (KITTI result files), "
              "`results.json` (the evaluation), `data/` (the simulated dataset).", ""]
    path = out / "report.md"
    write_output(path, "\n".join(lines), "the report")
    write_output(out / "timings.json", json.dumps({k: round(v, 2) for k, v in timings.items()}, indent=2) + "\n", "the timings")
    return path
