"""The engine's subcommands: train, predict, evaluate, visualize, demo and export (see cli.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional

from mvfan.errors import MvfanError

TRAIN_HELP = """\
Train a model config on VoD, Astyx or simulated data with the paper's recipe (AdamW, one-cycle
schedule, peak lr 0.003, batch 8, 80 epochs, gradient clip 10; the config's train section). Writes
RUN_DIR/config.yaml, checkpoints/last.pt (resumable) and best.pt, metrics.jsonl, tensorboard/ and
eval/. Under `torchrun --nproc_per_node N -m mvfan train ...` it trains data-parallel.
"""


def _runtime_options(p: argparse.ArgumentParser) -> None:
    """How a checkpoint is run (none of these change which model is run)."""
    p.add_argument("--batch-size", type=int, default=8, help="frames per forward pass (default 8)")
    p.add_argument("--device", help="cpu, cuda, cuda:N or mps (default: CUDA when available, else CPU)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                   help="auto (default): bf16 where this machine computes it natively (AMX or AVX512-BF16 CPUs, "
                   "bf16 GPUs), else fp32")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _common_inference(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", help="checkpoint file (RUN_DIR/checkpoints/best.pt or last.pt); the model is rebuilt from it alone")
    p.add_argument("--data-root", help="dataset root (default: data.root of the checkpoint's config)")
    p.add_argument("--split", default="val", help="split to run on (default val)")
    _runtime_options(p)


def add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a model (one command; resumable; multi-GPU with torchrun)", description=TRAIN_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="built-in config name (`mvfan configs`) or YAML file; not with --resume")
    p.add_argument("--out", help="run folder to create (RUN_DIR)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run saved in RUN_DIR where it stopped (its config and schedule)")
    p.add_argument("--data-root", help="dataset root (overrides data.root)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set train.precision=bf16 (repeatable)")
    p.add_argument("--epochs", type=int, help="same as --set train.epochs=N")
    p.add_argument("--max-steps", type=int, help="same as --set train.max_steps=N: a short run; the schedule spans it")
    p.add_argument("--device", help="cpu, cuda, cuda:N or mps (default: CUDA when available, else CPU)")
    p.add_argument("--num-workers", type=int, help="DataLoader workers (overrides train.num_workers)")
    p.add_argument("--no-val", action="store_true", help="do not validate (no best.pt); for splits without ground truth")
    p.add_argument("--skip-bad-frames", action="store_true", help="same as --set train.skip_bad_frames=true: leave out the "
                   "frames the start-up check finds unusable (listed twice, files missing or unreadable) instead of stopping")
    p.add_argument("--overwrite", action="store_true", help="start afresh in an --out folder that holds a run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run_train)


def run_train(args: argparse.Namespace) -> int:
    from mvfan.config import load_config
    from mvfan.engine.trainer import RunOptions, train
    from mvfan.eval.report import format_result

    if args.num_workers is not None and args.num_workers < 0:
        raise MvfanError(f"--num-workers: must be >= 0, got {args.num_workers}")
    options = RunOptions(data_root=args.data_root, device=args.device, num_workers=args.num_workers,
                         validate=not args.no_val, progress=not args.no_progress)
    if args.resume:
        clash = [name for name, given in (("--config", args.config), ("--out", args.out), ("--set", args.overrides),
                                          ("--epochs", args.epochs), ("--max-steps", args.max_steps),
                                          ("--skip-bad-frames", args.skip_bad_frames)) if given]
        if clash:
            raise MvfanError(f"--resume continues a run with its own config and schedule; {', '.join(clash)} cannot be combined with it")
        summary = train(None, Path(args.resume), options, resume=True)
    else:
        if not args.config or not args.out:
            raise MvfanError("give --config CFG and --out RUN_DIR (or --resume RUN_DIR)")
        overrides = list(args.overrides)
        if args.epochs is not None:
            overrides.append(f"train.epochs={args.epochs}")
        if args.max_steps is not None:
            overrides.append(f"train.max_steps={args.max_steps}")
        if args.skip_bad_frames:
            overrides.append("train.skip_bad_frames=true")
        cfg = load_config(args.config, overrides)
        summary = train(cfg, Path(args.out), options, overwrite=args.overwrite)
    if not summary.is_main:
        return 0
    if summary.final is not None:
        print(format_result(summary.final))
    best = f"; best {summary.best['metric']} = {summary.best['value']:.2f} at step {summary.best['step']}" if summary.best else ""
    skipped = f"; {summary.skipped_steps} steps skipped (non-finite loss or gradient)" if summary.skipped_steps else ""
    print(f"{summary.run_dir}: {summary.steps} of {summary.total_steps} steps in {summary.wall_s:.0f} s{best}{skipped}")
    return 128 + (summary.stop_signal or 2) if summary.interrupted else 0  # 130 for SIGINT, 143 for SIGTERM


def _load(args: argparse.Namespace):
    """(model, cfg, dataset, device, precision) for an inference command."""
    from mvfan.data.build import build_dataset
    from mvfan.engine.checkpoint import load_model
    from mvfan.engine.distributed import select_device
    from mvfan.engine.precision import check_precision, resolve_precision

    if args.batch_size < 1:
        raise MvfanError(f"--batch-size: must be >= 1, got {args.batch_size}")
    device = select_device(args.device)
    model, cfg, _ = load_model(args.checkpoint, device)
    precision, why = resolve_precision(args.precision, device, what="--precision")
    check_precision(precision, device)
    print(f"mvfan {args.command}: precision {precision} ({why})", file=sys.stderr)
    dataset = build_dataset(cfg, args.split, train=False, root=args.data_root or cfg.data.root)
    return model, cfg, dataset, device, precision


def add_predict(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="write detection files of a split with a checkpoint",
                       description="Run a checkpoint on a split and write one detection file per frame, empty ones included: "
                       "VoD KITTI result files in the camera frame (what the official VoD devkit reads), Astyx JSON "
                       "(docs/detection_files.md). `mvfan evaluate --pred-dir` scores them.")
    _common_inference(p)
    p.add_argument("--out", required=True, help="folder for the detection files")
    p.add_argument("--score-threshold", type=float, help="keep detections scoring at least this (default: the config's model.score_threshold)")
    p.add_argument("--overwrite", action="store_true", help="replace detection files already in --out")
    p.set_defaults(run=run_predict)


def _clear_detection_folder(out: Path, overwrite: bool) -> None:
    from mvfan.eval.detection_files import INCOMPLETE

    existing = sorted(p for p in out.glob("*") if p.suffix in (".txt", ".json")) if out.is_dir() else []
    if existing and not overwrite:
        raise MvfanError(f"--out {out}: holds {len(existing)} detection files already (e.g. {existing[0].name}); "
                         "they would join the evaluated frame set: use an empty folder or --overwrite")
    try:
        for path in existing + ([out / INCOMPLETE] if (out / INCOMPLETE).is_file() else []):
            path.unlink()
    except OSError as err:
        raise MvfanError(f"--out {out}: cannot remove {err.filename}: {err.strerror or err}") from None


def run_predict(args: argparse.Namespace) -> int:
    from mvfan.engine.inference import iter_predictions, write_detection_files
    from mvfan.reliability import Interrupted

    if not args.checkpoint:
        raise MvfanError("give --checkpoint CKPT")
    model, cfg, dataset, device, precision = _load(args)
    if args.score_threshold is not None:
        if not 0.0 <= args.score_threshold <= 1.0:
            raise MvfanError(f"--score-threshold: must be in [0, 1], got {args.score_threshold}")
        model.decode_kwargs["score_threshold"] = args.score_threshold
    out = Path(args.out)
    _clear_detection_folder(out, args.overwrite)
    counts = {"detections": 0, "empty": 0}

    def counted(stream):
        for det in stream:
            counts["detections"] += len(det)
            counts["empty"] += len(det) == 0
            yield det

    # Each frame's file is written as soon as it is predicted: memory stays that of one batch.
    dets = iter_predictions(model, dataset, batch_size=args.batch_size, device=device, precision=precision,
                            progress=not args.no_progress)
    try:
        paths = write_detection_files(dataset, counted(dets), out)
    except Interrupted as err:
        raise err.note(f"`mvfan predict ... --out {out} --overwrite` writes it again")
    print(f"{out}: {len(paths)} detection files ({counts['detections']} detections, {counts['empty']} frames without any) "
          f"for split {args.split!r}")
    return 0


def add_evaluate(sub: argparse._SubParsersAction) -> None:
    from mvfan.protocol_names import PROTOCOLS

    p = sub.add_parser(
        "evaluate",
        help="score a checkpoint or detection files with the official VoD or Astyx protocol",
        description="Score a folder of detection files (one per frame, docs/detection_files.md), or a checkpoint run on the "
        "split, against the split's ground truth with the official protocol (docs/evaluation.md): VoD prints 3D AP, BEV "
        "AP and AOS per class and their mean for the entire annotated area and the driving corridor; Astyx prints Car 3D "
        "and BEV AP for easy, moderate and hard. AP|R11 first, AP|R40 in brackets, percentages.",
    )
    p.add_argument("--dataset", choices=("vod", "astyx"), help="with --pred-dir: the protocol (required); with --checkpoint: taken from it")
    p.add_argument("--data-root", help="dataset root holding the split list and the ground truth (with --checkpoint: default its data.root)")
    p.add_argument("--split", default="val", help="split whose ground truth is used (default val)")
    p.add_argument("--pred-dir", help="folder of detection files: VoD <id>.txt (KITTI, camera frame), Astyx <id>.json")
    p.add_argument("--json", dest="json_file", metavar="FILE", help="also write the full results as JSON (layout in docs/evaluation.md)")
    p.add_argument("--protocol", choices=[n for names in PROTOCOLS.values() for n in names],
                   help="the definition to score with (default: vod for VoD, astyx for Astyx): vod = the VoD devkit as "
                   "maintained (its main branch, OpenPCDet's evaluator); vod-devkit-1.0.3 = the vod-tudelft 1.0.3 "
                   "package, with its +0.01 rad / +0.01 px detection offsets; astyx = Car IoU 0.5 on the correct boxes; "
                   "astyx-rpfa = the RPFA-Net pipeline behind the published Astyx numbers, geometry errors included")
    p.add_argument("--vod-devkit-1.0.3", dest="vod_devkit_1_0_3", action="store_true",
                   help="VoD: same as --protocol vod-devkit-1.0.3 (compare with numbers made with that package)")
    p.add_argument("--openpcdet-compat", action="store_true",
                   help="Astyx: same as --protocol astyx-rpfa (compare with the published Astyx numbers)")
    p.add_argument("--checkpoint", help="score a checkpoint instead: run it on the split and evaluate in memory (no --pred-dir)")
    _runtime_options(p)
    p.set_defaults(run=run_evaluate)


def evaluate_protocol(args: argparse.Namespace) -> Optional[str]:
    """The protocol the options ask for (None: the dataset's default); --protocol and its shortcuts must agree."""
    asked = {name for name, flag in (("vod-devkit-1.0.3", args.vod_devkit_1_0_3), ("astyx-rpfa", args.openpcdet_compat)) if flag}
    if args.protocol:
        asked.add(args.protocol)
    if len(asked) > 1:
        raise MvfanError(f"conflicting protocols: {', '.join(sorted(asked))}; give one")
    return asked.pop() if asked else None


def run_evaluate(args: argparse.Namespace) -> int:
    from mvfan.reliability import Interrupted

    try:
        return _evaluate(args)
    except Interrupted as err:
        raise err.note(f"nothing was written{f' ({args.json_file} is as it was)' if args.json_file else ''}")


def _evaluate(args: argparse.Namespace) -> int:
    from mvfan.eval.report import format_result
    from mvfan.eval.run import evaluate_prediction_dir

    if bool(args.pred_dir) == bool(args.checkpoint):
        raise MvfanError("give exactly one of --pred-dir DIR (detection files) and --checkpoint CKPT")
    if args.checkpoint:
        result = _evaluate_checkpoint(args)
    else:
        for flag, value in (("--dataset", args.dataset), ("--data-root", args.data_root)):
            if not value:
                raise MvfanError(f"--pred-dir needs {flag}")
        result = evaluate_prediction_dir(args.dataset, args.data_root, args.pred_dir, split=args.split,
                                         protocol=evaluate_protocol(args))
    print(format_result(result))
    if args.json_file:
        result.write_json(args.json_file)
    return 0


def _evaluate_checkpoint(args: argparse.Namespace):
    """The ProtocolResult of a checkpoint on a split (what `mvfan evaluate --checkpoint` prints)."""
    from mvfan.engine.inference import predict_dataset
    from mvfan.protocol_names import resolve_protocol
    from mvfan.eval.run import evaluate_detections

    protocol = evaluate_protocol(args)
    model, cfg, dataset, device, precision = _load(args)
    if args.dataset and args.dataset != cfg.data.dataset:
        raise MvfanError(f"--dataset {args.dataset}: the checkpoint's model is a {cfg.data.dataset} model")
    resolve_protocol(cfg.data.dataset, protocol)  # before the model runs over the split
    dets = predict_dataset(model, dataset, batch_size=args.batch_size, device=device, precision=precision,
                           progress=not args.no_progress)
    return evaluate_detections(dataset, dets, protocol=protocol)


def add_visualize(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("visualize", help="bird's-eye-view PNGs of a split with a checkpoint's detections",
                       description="Draw bird's-eye-view figures like the paper's qualitative ones: points coloured by "
                       "compensated Doppler (Astyx: radial velocity), ground truth per class in green / blue / yellow "
                       "(Car / Pedestrian / Cyclist), predictions in red. Headless; writes OUT/<frame_id>.png.")
    _common_inference(p)
    p.add_argument("--out", required=True, help="folder for the PNG files")
    p.add_argument("--frame", dest="frames", action="append", default=[], metavar="ID", help="frame to draw (repeatable)")
    p.add_argument("--num-frames", type=int, default=8, help="without --frame: draw the N frames with the most objects (default 8)")
    p.add_argument("--score-threshold", type=float, default=0.3, help="predictions below are not drawn (default 0.3)")
    p.set_defaults(run=run_visualize)


def run_visualize(args: argparse.Namespace) -> int:
    from mvfan.data.collate import collate
    from mvfan.engine.inference import predict_batch
    from mvfan.reliability import Interrupted
    from mvfan.viz.figures import pick_frames, render_figures

    if not args.checkpoint:
        raise MvfanError("give --checkpoint CKPT")
    model, cfg, dataset, device, precision = _load(args)
    indices = pick_frames(dataset, args.frames, args.num_frames)

    def predicted():  # one frame at a time, as each figure is drawn: the model itself, a batch of one
        for i in indices:
            frame = dataset[i]
            yield frame, predict_batch(model, collate([frame]), device, precision)[0]

    try:
        paths = render_figures(cfg, predicted(), Path(args.out), score_threshold=args.score_threshold)
    except Interrupted as err:  # each figure is written whole or not at all
        drawn = [dataset.frame_ids[i] for i in indices if (Path(args.out) / f"{dataset.frame_ids[i]}.png").is_file()]
        raise err.note(f"{args.out} holds the figures drawn so far, each complete ({len(drawn)} of {len(indices)} asked for)")
    for path in paths:
        print(path)
    return 0


def add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulate a small VoD dataset, train MVFAN on it, evaluate and draw it (minutes, on a CPU)",
                       description="The whole pipeline in one command (what `make demo` runs): simulate a VoD-format "
                       "dataset, train the `demo` config (MVFAN at reduced size; bf16 where the CPU computes it natively, else fp32), evaluate it with the "
                       "VoD protocol, print the table, and write figures and a markdown report to --out.")
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo); its data/, run/, detections/, "
                   "figures/, results.json, report.md and timings.json are replaced, other files are left alone")
    p.add_argument("--frames", type=int, default=None, help="simulated frames (default: the demo's)")
    p.add_argument("--max-steps", type=int, default=None, help="training steps (default: the demo config's)")
    p.add_argument("--device", help="cpu, cuda, cuda:N or mps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    from mvfan.engine.demo import DemoOptions, run_demo as demo

    opts = DemoOptions(out=Path(args.out), seed=args.seed, device=args.device, progress=not args.no_progress)
    if args.frames is not None:
        opts = opts.replace(frames=args.frames)
    if args.max_steps is not None:
        if args.max_steps < 1:
            raise MvfanError(f"--max-steps: must be >= 1, got {args.max_steps}")
        opts = opts.replace(max_steps=args.max_steps)
    demo(opts)
    return 0


def add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a checkpoint's weights and resolved config alone, to share or commit",
                       description="Copy the model state and resolved config of a training checkpoint to a new file, without "
                       "the optimizer, RNG states, metrics and run history. predict, evaluate and visualize read it like any "
                       "checkpoint (torch.load with weights_only=True).")
    p.add_argument("checkpoint", help="a checkpoint file (RUN_DIR/checkpoints/best.pt or last.pt)")
    p.add_argument("out", help="the file to write")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.set_defaults(run=run_export)


def run_export(args: argparse.Namespace) -> int:
    from mvfan.engine.checkpoint import export_weights
    from mvfan.reliability import Interrupted

    try:
        path, src = export_weights(args.checkpoint, args.out, overwrite=args.overwrite)
    except Interrupted as err:  # the checkpoint is written to a temporary file and renamed: all or nothing
        raise err.note(f"{args.out} was not written" + (" (the file there is as it was)" if Path(args.out).exists() else ""))
    where = f"step {src['step']}, epoch {src['epoch']}" if "step" in src and "epoch" in src else "no training position recorded"
    print(f"mvfan export: wrote {path} ({path.stat().st_size / 1e6:.1f} MB), the weights and config of {args.checkpoint} ({where})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    add_train(sub)
    add_predict(sub)
    add_visualize(sub)
    add_demo(sub)
    add_export(sub)


__all__ = ["add_evaluate", "register"]
