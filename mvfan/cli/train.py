"""The training commands: train, demo (simulate, train, evaluate and draw) and export (a checkpoint's weights alone, or its network as ONNX / OpenVINO)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mvfan.cli.args import add_data_root, add_no_progress, add_overwrite
from mvfan.errors import MvfanError

__all__ = ["add_demo", "add_export", "add_train"]

TRAIN_HELP = """\
Train a model config on VoD, Astyx or simulated data with the paper's recipe (AdamW, one-cycle
schedule, peak lr 0.003, batch 8, 80 epochs, gradient clip 10; the config's train section). Writes
RUN_DIR/config.yaml, checkpoints/last.pt (resumable) and best.pt, metrics.jsonl, tensorboard/ and
eval/. Under `torchrun --nproc_per_node N -m mvfan train ...` it trains data-parallel.
"""


def add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a model (one command; resumable; multi-GPU with torchrun)", description=TRAIN_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="built-in config name (`mvfan configs`) or YAML file; not with --resume")
    p.add_argument("--out", help="run folder to create (RUN_DIR)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run saved in RUN_DIR where it stopped (its config and schedule)")
    add_data_root(p, help="dataset root (overrides data.root)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set train.precision=bf16 (repeatable)")
    p.add_argument("--epochs", type=int, help="same as --set train.epochs=N")
    p.add_argument("--max-steps", type=int, help="same as --set train.max_steps=N: a short run; the schedule spans it")
    p.add_argument("--device", help="cpu, cuda, cuda:N or mps (default: CUDA when available, else CPU)")
    p.add_argument("--num-workers", type=int, help="DataLoader workers (overrides train.num_workers)")
    p.add_argument("--no-val", action="store_true", help="do not validate (no best.pt); for splits without ground truth")
    p.add_argument("--skip-bad-frames", action="store_true", help="same as --set train.skip_bad_frames=true: leave out the "
                   "frames the start-up check finds unusable (listed twice, files missing or unreadable) instead of stopping")
    add_overwrite(p, help="start afresh in an --out folder that holds a run")
    add_no_progress(p)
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
    add_no_progress(p, help=None)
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


EXPORT_FORMATS = ("weights", "onnx", "openvino")


def add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a checkpoint's weights alone, or its network as ONNX or OpenVINO for deployment",
                       description="--format weights: copy the model state and resolved config of a training checkpoint to a new "
                       "file, without the optimizer, RNG states, metrics and run history; predict, evaluate and visualize read it "
                       "like any checkpoint (torch.load with weights_only=True). --format onnx: the learned network as one ONNX "
                       "graph (opset 18, dynamic point and pillar counts) with the resolved config stored in it, checked against "
                       "the PyTorch model before it is written; --format openvino: the same as OpenVINO IR (OUT.xml and OUT.bin). "
                       "Exported files run with --backend onnxruntime or openvino wherever a checkpoint is accepted "
                       "(docs/deploy.md; needs pip install 'mvfan[deploy]').")
    p.add_argument("checkpoint", help="a checkpoint file (RUN_DIR/checkpoints/best.pt or last.pt)")
    p.add_argument("out", help="the file to write (.pt, .onnx, or .xml for OpenVINO)")
    p.add_argument("--format", choices=EXPORT_FORMATS, help="what to write (default: from OUT's suffix: .onnx onnx, .xml openvino, "
                   "else weights)")
    add_overwrite(p, help="replace OUT if it exists")
    q = p.add_argument_group("INT8 (with --format openvino)", "post-training quantisation with NNCF, calibrated on training frames "
                             "(docs/deploy.md#int8)")
    q.add_argument("--int8", action="store_true", help="quantise the network to INT8 (weights per channel, activations per tensor)")
    q.add_argument("--calib-split", help="split whose frames set the quantisation ranges (default: data.train_split of the "
                   "checkpoint's config); it must not share frames with data.val_split")
    q.add_argument("--calib-frames", type=int, default=128, help="calibration frames, spread evenly over the split (default 128)")
    add_data_root(q, help="dataset root of the calibration frames (default: data.root of the checkpoint's config)")
    add_no_progress(q)
    p.set_defaults(run=run_export)


def _export_format(args: argparse.Namespace) -> str:
    suffix = Path(args.out).suffix
    guessed = {".onnx": "onnx", ".xml": "openvino"}.get(suffix, "weights")
    fmt = args.format or guessed
    if fmt == "onnx" and suffix != ".onnx":
        raise MvfanError(f"--format onnx: name the file NAME.onnx, got {args.out}")
    if fmt == "openvino" and suffix != ".xml":
        raise MvfanError(f"--format openvino: name the file NAME.xml (NAME.bin is written beside it), got {args.out}")
    return fmt


def run_export(args: argparse.Namespace) -> int:
    from mvfan.engine.checkpoint import export_weights
    from mvfan.reliability import Interrupted

    fmt = _export_format(args)
    if args.int8 and fmt != "openvino":
        raise MvfanError(f"--int8: writes an OpenVINO model; use --format openvino and OUT.xml (got --format {fmt})")
    for flag, value in (("--calib-split", args.calib_split), ("--data-root", args.data_root)):
        if value is not None and not args.int8:
            raise MvfanError(f"{flag}: only with --int8 (the calibration frames)")
    if args.int8 and args.calib_frames < 1:
        raise MvfanError(f"--calib-frames: must be >= 1, got {args.calib_frames}")
    if fmt != "weights":
        return _export_graph(args, fmt)
    try:
        path, src = export_weights(args.checkpoint, args.out, overwrite=args.overwrite)
    except Interrupted as err:  # the checkpoint is written to a temporary file and renamed: all or nothing
        raise err.note(f"{args.out} was not written" + (" (the file there is as it was)" if Path(args.out).exists() else ""))
    where = f"step {src['step']}, epoch {src['epoch']}" if "step" in src and "epoch" in src else "no training position recorded"
    print(f"mvfan export: wrote {path} ({path.stat().st_size / 1e6:.1f} MB), the weights and config of {args.checkpoint} ({where})")
    return 0


def _export_graph(args: argparse.Namespace, fmt: str) -> int:
    from mvfan.deploy.export import OPSET, export_openvino, onnx_bytes
    from mvfan.engine.checkpoint import load_model
    from mvfan.io import write_atomic
    from mvfan.reliability import Interrupted

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise MvfanError(f"{out}: exists; pass --overwrite to replace it")
    model, cfg, _ = load_model(args.checkpoint, "cpu")
    print(f"mvfan export: tracing the network of {args.checkpoint} ({cfg.data.dataset}, "
          f"multi_view={cfg.model.multi_view}, positional_map={cfg.model.positional_map}, radar_assisted={cfg.model.radar_assisted}) "
          f"to ONNX opset {OPSET}", file=sys.stderr)
    try:
        data, agreement = onnx_bytes(model, cfg, source=str(args.checkpoint))
        if fmt == "onnx":
            out.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(out, data)
        elif args.int8:
            _export_int8(args, model, cfg, data, out)
        else:
            export_openvino(data, out, overwrite=args.overwrite)
    except Interrupted as err:
        raise err.note(f"{out} was not written" + (" (the file there is as it was)" if out.exists() else ""))
    except MvfanError as err:
        raise MvfanError(f"{out}: {err}") from None
    size = out.stat().st_size + (out.with_suffix(".bin").stat().st_size if fmt == "openvino" else 0)
    what = f"{fmt}, int8" if args.int8 else fmt
    checked = "the model (before quantisation)" if args.int8 else "the model"
    print(f"mvfan export: wrote {out} ({size / 1e6:.1f} MB, {what}); ONNX Runtime reproduces {checked} on a probe frame "
          f"({agreement.describe()})")
    return 0


def _export_int8(args: argparse.Namespace, model, cfg, onnx_data: bytes, out: Path) -> None:
    """Quantise the exported network on calibration frames and write it as OpenVINO IR."""
    from mvfan.datasets.build import build_dataset
    from mvfan.deploy.export import save_openvino
    from mvfan.deploy.quantize import FLOAT_PARTS, check_calibration_split, int8_openvino_model, quantized_layers

    split = args.calib_split or cfg.data.train_split
    root = args.data_root or cfg.data.root
    try:
        dataset = build_dataset(cfg, split, train=False, root=root)
    except MvfanError as err:
        raise MvfanError(f"--calib-split {split}: {err}") from None
    if split != cfg.data.val_split:
        try:
            val_ids = build_dataset(cfg, cfg.data.val_split, train=False, root=root).frame_ids
        except MvfanError:
            val_ids = ()
            print(f"mvfan export: note: the validation split {cfg.data.val_split} cannot be read; the calibration split "
                  "is not checked against it", file=sys.stderr)
    else:
        val_ids = dataset.frame_ids
    check_calibration_split(dataset.frame_ids, val_ids, split, cfg.data.val_split)
    print(f"mvfan export: INT8 calibration on {min(len(dataset), args.calib_frames)} frames of {split}", file=sys.stderr)
    quantized = int8_openvino_model(model, onnx_data, dataset, split, args.calib_frames, progress=not args.no_progress)
    save_openvino(quantized, out, overwrite=args.overwrite)
    print(f"mvfan export: {quantized_layers(quantized)} layers run in INT8"
          + (f"; kept in floating point: {', '.join(FLOAT_PARTS)}" if FLOAT_PARTS else ""), file=sys.stderr)
