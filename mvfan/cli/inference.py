"""The commands that run or score a checkpoint: predict, evaluate (also of detection files) and visualize."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Optional

from mvfan.cli.args import add_checkpoint_inputs, add_data_root, add_dataset, add_overwrite, add_runtime_options
from mvfan.errors import MvfanError

__all__ = ["add_evaluate", "add_predict", "add_visualize"]


def _load(args: argparse.Namespace):
    """(model, cfg, dataset, device, precision) for an inference command."""
    from mvfan.datasets.build import build_dataset
    from mvfan.engine.checkpoint import load_model
    from mvfan.engine.distributed import select_device
    from mvfan.engine.precision import check_precision, resolve_precision

    if args.batch_size < 1:
        raise MvfanError(f"--batch-size: must be >= 1, got {args.batch_size}")
    device = select_device(args.device)
    backend = checkpoint_backend(args.checkpoint, getattr(args, "backend", None))
    if backend != "torch":
        model, cfg, precision = load_exported(args.checkpoint, backend, device, args.precision, args.command)
    else:
        model, cfg, _ = load_model(args.checkpoint, device)
        precision, why = resolve_precision(args.precision, device, what="--precision")
        check_precision(precision, device)
        print(f"mvfan {args.command}: precision {precision} ({why})", file=sys.stderr)
    dataset = build_dataset(cfg, args.split, train=False, root=args.data_root or cfg.data.root)
    return model, cfg, dataset, device, precision


EXPORTED_SUFFIXES = {".onnx": "onnxruntime", ".xml": "openvino"}


def checkpoint_backend(path, backend: Optional[str]) -> str:
    """The backend that runs ``path``: ``backend`` if given, else from the file's suffix."""
    suffix = Path(str(path)).suffix if path else ""
    if backend is None:
        return EXPORTED_SUFFIXES.get(suffix, "torch")
    if backend == "torch" and suffix in EXPORTED_SUFFIXES:
        raise MvfanError(f"--checkpoint {path}: an exported model runs with --backend onnxruntime or openvino, not torch")
    if backend == "onnxruntime" and suffix == ".xml":
        raise MvfanError(f"--checkpoint {path}: an OpenVINO model runs with --backend openvino")
    return backend


def load_exported(path, backend: str, device, precision_arg: str, command: str):
    """(model, cfg, precision) of an exported file, or of a checkpoint exported in memory, run by ``backend``.

    The precision is the runtime's: ONNX Runtime fp32; OpenVINO fp32, or bf16 where ``auto`` finds
    this CPU computing it natively. The returned precision is what the engine passes to its own
    (PyTorch) pre- and post-processing: fp32.
    """
    from mvfan.deploy.runtime import ExportedModel
    from mvfan.engine.precision import resolve_precision

    if device.type != "cpu":
        raise MvfanError(f"--backend {backend} runs on the CPU; drop --device {device} or use --backend torch")
    if precision_arg == "fp16" or (backend == "onnxruntime" and precision_arg == "bf16"):
        raise MvfanError(f"--backend {backend}: --precision {precision_arg} is not available"
                         + ("; ONNX Runtime runs fp32 (OpenVINO also runs bf16)" if backend == "onnxruntime" else "; use fp32 or bf16"))
    precision = "fp32"
    if backend == "openvino":
        precision, _ = resolve_precision(precision_arg, device, what="--precision")
    if Path(str(path)).suffix in EXPORTED_SUFFIXES:
        model = ExportedModel.load(path, backend, precision=precision)
    else:
        from mvfan.deploy.export import onnx_bytes
        from mvfan.engine.checkpoint import load_model

        torch_model, cfg, _ = load_model(path, "cpu")
        print(f"mvfan {command}: exporting {path} to ONNX in memory for {backend}", file=sys.stderr)
        data, _ = onnx_bytes(torch_model, cfg, source=str(path))
        model = ExportedModel.from_bytes(data, backend, precision=precision, source=str(path))
    print(f"mvfan {command}: backend {model.describe()}", file=sys.stderr)
    return model, model.config, "fp32"


def add_predict(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="write detection files of a split with a checkpoint",
                       description="Run a checkpoint on a split and write one detection file per frame, empty ones included: "
                       "VoD KITTI result files in the camera frame (what the official VoD devkit reads), Astyx JSON "
                       "(docs/detection_files.md). `mvfan evaluate --pred-dir` scores them.")
    add_checkpoint_inputs(p)
    p.add_argument("--out", required=True, help="folder for the detection files")
    p.add_argument("--score-threshold", type=float, help="keep detections scoring at least this (default: the config's model.score_threshold)")
    add_overwrite(p, help="replace detection files already in --out")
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
    decoding = None  # the config's
    if args.score_threshold is not None:
        if not 0.0 <= args.score_threshold <= 1.0:
            raise MvfanError(f"--score-threshold: must be in [0, 1], got {args.score_threshold}")
        decoding = dataclasses.replace(model.decoding, score_threshold=args.score_threshold)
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
                            progress=not args.no_progress, decoding=decoding)
    try:
        paths = write_detection_files(dataset, counted(dets), out)
    except Interrupted as err:
        raise err.note(f"`mvfan predict ... --out {out} --overwrite` writes it again")
    print(f"{out}: {len(paths)} detection files ({counts['detections']} detections, {counts['empty']} frames without any) "
          f"for split {args.split!r}")
    return 0


def add_evaluate(sub: argparse._SubParsersAction) -> None:
    from mvfan.config.dataset_names import PROTOCOLS

    p = sub.add_parser(
        "evaluate",
        help="score a checkpoint or detection files with the official VoD or Astyx protocol",
        description="Score a folder of detection files (one per frame, docs/detection_files.md), or a checkpoint run on the "
        "split, against the split's ground truth with the official protocol (docs/evaluation.md): VoD prints 3D AP, BEV "
        "AP and AOS per class and their mean for the entire annotated area and the driving corridor; Astyx prints Car 3D "
        "and BEV AP for easy, moderate and hard. AP|R11 first, AP|R40 in brackets, percentages.",
    )
    add_dataset(p, help="with --pred-dir: the protocol (required); with --checkpoint: taken from it")
    add_data_root(p, help="dataset root holding the split list and the ground truth (with --checkpoint: default its data.root)")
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
    add_runtime_options(p)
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
    from mvfan.datasets.evaluate import evaluate_prediction_dir
    from mvfan.eval.report import format_result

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
    from mvfan.config.dataset_names import resolve_protocol
    from mvfan.datasets.evaluate import evaluate_detections
    from mvfan.engine.inference import predict_dataset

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
    add_checkpoint_inputs(p)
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
