"""`mvfan bench`: end-to-end latency per frame of PointPillars and MVFAN, with a per-stage breakdown.

For every selected input (``vod_1scan``, ``vod_5scan``: simulated; ``astyx``: the release that
``--astyx-root`` or ``$MVFAN_ASTYX_ROOT`` names), model (``pointpillars``, ``mvfan``) and precision
(``auto``, ``fp32``, ``bf16``) one worker process builds the model of the built-in config with
seeded random weights (:func:`config_name`) and runs batch-1 inference frame by frame, timing
``preprocess`` (reading, filters, crop, collation), the network's stages (forward hooks: ``bev_view``,
``cyl_view``, ``positional_map``, ``radar_backbone``, ``bev_backbone``, ``head``; ``other`` is the
rest) and ``decode``. The workers of one input run their timed frames in alternating blocks
(``ROUNDS``, the order reversed every round); each reports the median and p90 of its end-to-end
times and its peak memory (resident set on the CPU, allocated device memory on CUDA), and the JSON
names the machine and, per figure, the precision and kernel layout. ``decode_full_ms`` decodes with
every anchor above a zero threshold. ``--scaling`` times Astyx-like frames of fixed point counts
(``SCALING_POINTS``); ``--reference`` the plain model instead of
:func:`mvfan.engine.fast_inference.optimize_for_inference`.

``--backends`` adds the exported runtimes (``onnxruntime`` fp32; ``openvino`` fp32, bf16 and int8,
NNCF-quantised on the input's first :data:`INT8_CALIBRATION_FRAMES` frames), each running the
network exported in memory (:mod:`mvfan.deploy`) in its own worker, alternated with the others, with
the stages ``preprocess``, ``plan``, ``network``, ``other`` and ``decode``. A figure's key is its
precision for torch (``bf16``) and ``BACKEND-PRECISION`` otherwise (``openvino-int8``).

What the figures mean and how to read them: docs/speed.md, "Measuring: `mvfan bench`".
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from mvfan.errors import MvfanError

INPUTS = ("vod_1scan", "vod_5scan", "astyx")
INPUT_DATASET = {"vod_1scan": "vod", "vod_5scan": "vod", "astyx": "astyx"}  # whose built-in model configs time each input
MODELS = ("pointpillars", "mvfan")
PRECISIONS = ("auto", "fp32", "bf16", "int8")
ROUNDS = 5
BACKENDS = ("torch", "onnxruntime", "openvino")
# What each backend runs in: torch and OpenVINO fp32 / bf16 (auto: bf16 where native), ONNX Runtime
# fp32, OpenVINO also int8 (calibrated on the input's first frames; the other layers as auto).
BACKEND_PRECISIONS = {"torch": ("fp32", "bf16"), "onnxruntime": ("fp32",), "openvino": ("fp32", "bf16", "int8")}
INT8_CALIBRATION_FRAMES = 8
STAGES = ("preprocess", "plan", "network", "bev_view", "cyl_view", "positional_map", "radar_backbone", "bev_backbone", "head", "other", "decode")
_HOOKED = {"bev_view": "bev_view", "cyl_view": "cyl_view", "pos_map": "positional_map", "radar_backbone": "radar_backbone",
           "backbone": "bev_backbone", "head": "head"}
SCALING_POINTS = (250, 1000, 2000, 5000, 10000)


def config_name(input_name: str, model: str) -> str:
    return f"{INPUT_DATASET[input_name]}_{model}"


def split_names(text: str, allowed: Sequence[str], what: str) -> List[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in allowed]
    if not names or bad:
        raise MvfanError(f"--{what}: expected a comma-separated subset of {', '.join(allowed)}, got {text!r}")
    return names


ASTYX_ROOT_ENV = "MVFAN_ASTYX_ROOT"


def find_astyx_root(given: Optional[str]) -> Path:
    """The Astyx HiRes2019 release the ``astyx`` input reads: ``given`` (``--astyx-root``), else ``$MVFAN_ASTYX_ROOT``."""
    where = f"--astyx-root {given}" if given else f"{ASTYX_ROOT_ENV}={os.environ.get(ASTYX_ROOT_ENV, '')}"
    given = given or os.environ.get(ASTYX_ROOT_ENV)
    if not given:
        raise MvfanError(f"the astyx input (and --scaling) reads an Astyx HiRes2019 release: give --astyx-root DIR or set "
                         f"{ASTYX_ROOT_ENV}=DIR (a simulated one: `mvfan simulate --format astyx --out DIR`), or leave astyx "
                         "out of --inputs")
    root = Path(given)
    if not (root / "radar_6455").is_dir():
        raise MvfanError(f"{where}: no Astyx release there (expected a radar_6455/ folder)")
    return root


# ---------------------------------------------------------------------------------------- worker


class _StageTimer:
    """Forward pre/post hooks that add each stage's wall time (ms) to ``self.ms``."""

    def __init__(self, model, device) -> None:
        import torch

        self.ms: Dict[str, float] = {}
        self.sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
        for attr, stage in _HOOKED.items():
            module = getattr(model, attr, None)
            if module is not None:
                self._hook(module, stage)

    def _hook(self, module, stage: str) -> None:
        start: Dict[str, float] = {}

        def pre(_m, _i):
            self.sync()
            start["t"] = time.perf_counter()

        def post(_m, _i, _o):
            self.sync()
            self.ms[stage] = self.ms.get(stage, 0.0) + (time.perf_counter() - start["t"]) * 1e3

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)


def _peak_memory_mb(device) -> Optional[float]:
    import torch

    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    try:
        import resource
    except ImportError:  # Windows
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024  # bytes on macOS, KiB on Linux


def _scaled_frames(dataset, counts: Sequence[int], seed: int = 0):
    """One frame per count, of exactly that many in-range points drawn from the dataset's frames."""
    import numpy as np
    import torch

    first = dataset[0]
    pool = torch.cat([dataset[i].points for i in range(len(dataset))])  # (M, C) in-range points
    if pool.shape[0] == 0:
        raise MvfanError("bench --scaling: the Astyx frames hold no point inside the detection range")
    rng = np.random.default_rng(seed)
    frames = []
    for n in counts:
        pick = torch.from_numpy(rng.integers(0, pool.shape[0], size=n))
        pts = pool[pick].clone()
        pts[:, :3] += torch.from_numpy(rng.normal(0.0, 0.05, size=(n, 3))).to(pts.dtype)
        frames.append(dataclasses.replace(first, frame_id=f"scaling_{n}", points=pts))
    return frames


class _Worker:
    """One (input, model, precision) configuration, built and warmed up, timing frames on request."""

    def __init__(self, job: Dict[str, Any]) -> None:
        import torch

        from mvfan.config import load_config
        from mvfan.datasets.build import build_dataset
        from mvfan.engine.fast_inference import optimize_for_inference
        from mvfan.model import build_model

        if job["retain_memory"]:
            from mvfan.engine.memory import retain_freed_memory

            retain_freed_memory()
        if job.get("threads"):
            torch.set_num_threads(int(job["threads"]))
        self.job = job
        self.device = device = torch.device(job["device"])
        overrides = ["data.num_scans=5"] if job["input"] == "vod_5scan" else []
        cfg = load_config(config_name(job["input"], job["model"]), overrides)
        self.dataset = build_dataset(cfg, job["split"], train=False, root=job["root"])
        if len(self.dataset) == 0:
            raise MvfanError(f"bench: split {job['split']} of {job['root']} has no frames")
        torch.manual_seed(0)
        model = build_model(cfg).to(device).eval()
        self.kernels = "reference model, default layout"
        self.exported = job.get("backend", "torch") != "torch"
        if self.exported:
            self.net = self.inner = _exported(model, cfg, self.dataset, job)
            self.kernels = f"exported graph, {self.net.describe()}"
        elif job["reference"]:
            self.net, self.inner = model, model
        else:
            self.net = optimize_for_inference(model, job["precision"], device=device)
            self.inner = self.net.model
            self.kernels = self.net.kernel_plan.describe()
        self.timer = _StageTimer(self.inner, device)
        self.scaled = _scaled_frames(self.dataset, [job["points"]] * (job["frames"] + job["warmup"])) if job.get("points") else None
        self.sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
        self.index = 0
        self.last = None
        self.frames(job["warmup"])

    def frames(self, n: int) -> Dict[str, List]:
        """Time the next ``n`` frames: their per-stage rows (ms) and point counts."""
        import torch

        from mvfan.data.collate import collate
        from mvfan.engine.precision import autocast

        rows: List[Dict[str, float]] = []
        points: List[int] = []
        with torch.no_grad():
            for _ in range(n):
                self.timer.ms.clear()
                t0 = time.perf_counter()
                i, self.index = self.index, self.index + 1
                frame = self.scaled[i % len(self.scaled)] if self.scaled is not None else self.dataset[i % len(self.dataset)]
                batch = collate([frame])
                batch_points = batch.points.to(self.device)
                self.sync()
                t1 = time.perf_counter()
                with autocast(self.job["precision"] if self.job["reference"] else "fp32", self.device):
                    output = self.net(batch_points)
                self.sync()
                t2 = time.perf_counter()
                self.net.decode(output, batch.frame_ids)
                self.sync()
                t3 = time.perf_counter()
                stages = dict(self.net.stage_ms) if self.exported else self.timer.ms
                row = {"preprocess": (t1 - t0) * 1e3, **stages, "decode": (t3 - t2) * 1e3}
                row["other"] = (t2 - t1) * 1e3 - sum(stages.values())
                row["total"] = (t3 - t0) * 1e3
                rows.append(row)
                points.append(frame.points.shape[0])
                self.last = (output, batch.frame_ids)
        return {"rows": rows, "points": points}

    def finish(self) -> Dict[str, Any]:
        """Peak memory, the decoding cost with many boxes, and what ran (machine, kernels)."""
        import torch

        from mvfan.engine.machine import describe

        with torch.no_grad():
            # The cost of NMS with many boxes: every anchor above a zero threshold, nms_pre_max a class.
            output, frame_ids = self.last
            every_anchor = dataclasses.replace(self.inner.decoding, score_threshold=0.0)
            t = time.perf_counter()
            self.net.decode(output, frame_ids, every_anchor)
            self.sync()
            decode_full = (time.perf_counter() - t) * 1e3
        backend = self.net.describe() if self.exported else f"torch {torch.__version__} ({self.job['precision']})"
        return {"peak_mem_mb": _peak_memory_mb(self.device), "decode_full_ms": decode_full, "threads": torch.get_num_threads(),
                "kernels": self.kernels, "machine": describe(self.device).as_dict(), "backend": backend}


def _exported(model, cfg, dataset, job: Dict[str, Any]):
    """``model`` exported in memory and run by the job's backend and precision (an ExportedModel)."""
    from mvfan.deploy.export import onnx_bytes
    from mvfan.deploy.runtime import ExportedModel

    data, _ = onnx_bytes(model, cfg, source=f"bench {job['model']}", check=False)
    threads = int(job["threads"]) if job.get("threads") else None
    if job["precision"] == "int8":
        from mvfan.deploy.quantize import int8_openvino_model

        quantized = int8_openvino_model(model, data, dataset, job["split"], INT8_CALIBRATION_FRAMES, progress=False)
        return ExportedModel.from_openvino(quantized, threads=threads, precision=job["float_precision"], source="bench int8")
    return ExportedModel.from_bytes(data, job["backend"], threads=threads, precision=job["precision"], source=f"bench {job['model']}")


def variant_name(backend: str, precision: str) -> str:
    """The key of a figure: the precision for torch (``bf16``), ``BACKEND-PRECISION`` otherwise."""
    return precision if backend == "torch" else f"{backend}-{precision}"


def _figures(job: Dict[str, Any], rows: List[Dict[str, float]], points: List[int], final: Dict[str, Any]) -> Dict[str, Any]:
    totals = sorted(r["total"] for r in rows)
    stages = {s: statistics.median(r.get(s, 0.0) for r in rows) for s in STAGES if any(s in r for r in rows)}
    return {
        "median_ms": statistics.median(totals), "p90_ms": _percentile(totals, 0.9), "peak_mem_mb": final["peak_mem_mb"],
        "stages_ms": stages, "decode_full_ms": final["decode_full_ms"], "points_mean": statistics.mean(points),
        "frames": len(rows), "threads": final["threads"], "precision_reason": job["precision_reason"], "kernels": final["kernels"],
        "backend": final["backend"], "precision": job["precision"],
    }


def serve(job: Dict[str, Any]) -> None:
    """Worker loop: build and warm up, then time ``N`` frames for each line ``N`` on stdin (one JSON line
    back each); ``end`` prints the final record and returns."""
    # The replies get standard output to themselves: what libraries print (NNCF's log, a runtime's
    # notes, from Python or C) goes to standard error, the worker's log.
    replies = os.fdopen(os.dup(sys.stdout.fileno()), "w", buffering=1)
    sys.stdout.flush()
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    sys.stdout = sys.stderr
    worker = _Worker(job)
    print(json.dumps({"ready": True}), file=replies, flush=True)
    for line in sys.stdin:
        if line.strip() == "end":
            break
        print(json.dumps(worker.frames(int(line))), file=replies, flush=True)
    print(json.dumps(worker.finish()), file=replies, flush=True)


def _percentile(sorted_values: Sequence[float], q: float) -> float:
    """Linear-interpolation percentile (numpy's default) of sorted values."""
    pos = (len(sorted_values) - 1) * q
    lo, hi = math.floor(pos), math.ceil(pos)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


class _WorkerProcess:
    """A worker (``python -m mvfan.bench JOB``) driven over its stdin / stdout."""

    def __init__(self, job: Dict[str, Any], log_dir: Path) -> None:
        self.job = job
        self.name = f"{job['input']} / {job['model']} / {variant_name(job.get('backend', 'torch'), job['precision'])}"
        self.errors = open(log_dir / f"worker_{len(list(log_dir.iterdir()))}.log", "w+")
        self.proc = None
        if not job["reference"] and job.get("backend", "torch") == "torch":
            # The layout probe (mvfan.engine.kernels) of a machine's first run goes into the cache in a
            # process of its own, so that the worker's peak memory is the inference's alone.
            planned = subprocess.run([sys.executable, "-m", "mvfan.bench", "--plan", json.dumps(job)], stdout=subprocess.DEVNULL,
                                     stderr=self.errors, env=dict(os.environ))
            if planned.returncode != 0:
                self.proc = None
                self._fail()
        self.proc = subprocess.Popen([sys.executable, "-m", "mvfan.bench", json.dumps(job)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.errors, text=True, env=dict(os.environ))
        try:
            self._reply()  # {"ready": true} once built and warmed up
        except BaseException:  # a failure or a signal while it starts: it is not in the caller's list yet
            self.close()
            raise

    def _reply(self) -> Dict[str, Any]:
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait()
            self._fail()
        return json.loads(line)

    def _fail(self) -> None:
        self.errors.seek(0)
        tail = self.errors.read().strip().splitlines()[-5:]
        self.errors.close()
        raise MvfanError(f"bench: the worker for {self.name} failed:\n  " + "\n  ".join(tail))

    def ask(self, command: str) -> Dict[str, Any]:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return self._reply()

    def close(self) -> None:
        """Stop the worker process (it is killed: it holds nothing to save) and close its log."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if self.proc is not None:
            for stream in (self.proc.stdin, self.proc.stdout):
                try:
                    stream.close()
                except (OSError, ValueError):
                    pass
        self.errors.close()


def _run_group(jobs: List[Dict[str, Any]], frames: int, log_dir: Path) -> List[Dict[str, Any]]:
    """Run configurations side by side: timed frames in alternating blocks; their figures in order."""
    workers: List[_WorkerProcess] = []
    try:
        for job in jobs:  # built one after the other, so that no two warm up at once
            workers.append(_WorkerProcess(job, log_dir))
        rounds = max(1, min(ROUNDS, frames))
        blocks = [frames // rounds + (1 if r < frames % rounds else 0) for r in range(rounds)]
        collected = [{"rows": [], "points": []} for _ in workers]
        for r, n in enumerate(blocks):
            order = list(range(len(workers))) if r % 2 == 0 else list(range(len(workers)))[::-1]
            for w in order:
                got = workers[w].ask(str(n))
                collected[w]["rows"] += got["rows"]
                collected[w]["points"] += got["points"]
        finals = [w.ask("end") for w in workers]
        return [dict(_figures(job, c["rows"], c["points"], f), machine=f["machine"]) for job, c, f in zip(jobs, collected, finals)]
    finally:
        for w in workers:
            w.close()


# ---------------------------------------------------------------------------------------- driver


@dataclasses.dataclass
class BenchOptions:
    inputs: Sequence[str] = INPUTS
    models: Sequence[str] = MODELS
    precisions: Sequence[str] = ("auto",)
    backends: Sequence[str] = ("torch",)
    frames: int = 30
    warmup: int = 5
    astyx_root: Optional[str] = None
    astyx_split: Optional[str] = None
    reference: bool = False
    retain_memory: bool = True
    threads: int = 0
    device: str = "cpu"
    scaling: bool = False
    scaling_points: Sequence[int] = SCALING_POINTS
    progress: bool = True


def _prepare_inputs(tmp: Path, opts: BenchOptions) -> Dict[str, Dict[str, str]]:
    from mvfan.sim import write_dataset

    n = max(opts.frames + opts.warmup, 8)
    roots: Dict[str, Dict[str, str]] = {}
    needed = {"astyx"} if opts.scaling else set(opts.inputs)
    if "astyx" in needed:  # first: a missing release is an error before anything is simulated
        root = find_astyx_root(opts.astyx_root)
        split = opts.astyx_split or ("dev_val" if (root / "ImageSets" / "dev_val.txt").is_file() else "train")
        roots["astyx"] = {"root": str(root), "split": split, "source": f"{root}, split {split}"}
    if "vod_1scan" in needed:
        write_dataset("vod", tmp / "vod_1scan", n, scans=1, seed=0, progress=False, val_fraction=0.0)
        roots["vod_1scan"] = {"root": str(tmp / "vod_1scan"), "split": "train", "source": "simulated"}
    if "vod_5scan" in needed:
        write_dataset("vod", tmp / "vod_5scan", n, scans=5, seed=0, progress=False, val_fraction=0.0)
        roots["vod_5scan"] = {"root": str(tmp / "vod_5scan"), "split": "train", "source": "simulated"}
    return {name: roots[name] for name in INPUTS if name in roots}


def resolve_precisions(names: Sequence[str], device: str) -> Dict[str, str]:
    """Resolved precision -> why, for the requested ones (``auto`` by this machine; duplicates merged)."""
    import torch

    from mvfan.engine.precision import resolve_precision

    out: Dict[str, str] = {}
    for name in names:
        if name == "int8":
            out.setdefault("int8", "set explicitly (OpenVINO, NNCF post-training quantisation)")
            continue
        precision, why = resolve_precision(name, torch.device(device), what="--precisions")
        out.setdefault(precision, why)
    return out


def variants(backends: Sequence[str], names: Sequence[str], device: str) -> List[Dict[str, str]]:
    """The (backend, precision, why) runs to time: each backend with each requested precision it
    runs (:data:`BACKEND_PRECISIONS`; ``auto`` is this machine's choice where the backend runs it,
    else fp32); an error when a backend runs none of them."""
    resolved = resolve_precisions(names, device)
    auto = resolve_precisions(["auto"], device) if "auto" in names else {}
    out = []
    for backend in backends:
        if backend != "torch" and device != "cpu":
            raise MvfanError(f"bench: --backends {backend} runs on the CPU; drop --device {device}")
        runs: Dict[str, str] = {}
        for name in names:
            if name == "auto":
                precision, why = next(iter(auto.items()))
                if precision not in BACKEND_PRECISIONS[backend]:
                    precision, why = "fp32", f"auto: {backend} runs fp32"
                runs.setdefault(precision, why)
            else:
                precision = resolve_precisions([name], device)
                for p, why in precision.items():
                    if p in BACKEND_PRECISIONS[backend]:
                        runs.setdefault(p, why)
        if not runs:
            raise MvfanError(f"bench: --backends {backend} runs {', '.join(BACKEND_PRECISIONS[backend])}, none of --precisions "
                             f"{', '.join(resolved)}")
        out += [{"backend": backend, "precision": p, "why": why} for p, why in runs.items()]
    return out


def run_bench(opts: BenchOptions, log=print) -> Dict[str, Any]:
    """Run every selected configuration; returns ``{"machine": {...}, INPUT: {MODEL: {PRECISION: figures}}}``
    (``--scaling``: ``{"machine": {...}, "scaling": {POINTS: {MODEL: {PRECISION: figures}}}}``)."""
    from tqdm import tqdm

    if opts.frames < 1 or opts.warmup < 0:
        raise MvfanError(f"bench: --frames must be >= 1 and --warmup >= 0, got {opts.frames} and {opts.warmup}")
    runs = variants(opts.backends, opts.precisions, opts.device)
    if opts.reference and any(r["backend"] != "torch" for r in runs):
        raise MvfanError("bench: --reference times the plain PyTorch model; not with --backends onnxruntime or openvino")
    auto_float = next(iter(resolve_precisions(["auto"], opts.device)))
    for run in runs:
        log(f"precision {run['precision']} ({run['why']})" if list(opts.backends) == ["torch"]
            else f"{run['backend']}: precision {run['precision']} ({run['why']})")
    with tempfile.TemporaryDirectory(prefix="mvfan-bench-") as tmp:
        roots = _prepare_inputs(Path(tmp), opts)
        logs = Path(tmp) / "logs"
        logs.mkdir()
        for name, r in roots.items():
            log(f"input {name}: {r['source']}")
        base = dict(frames=opts.frames, warmup=opts.warmup, reference=opts.reference, threads=opts.threads, device=opts.device,
                    retain_memory=opts.retain_memory)
        groups = [str(p) for p in opts.scaling_points] if opts.scaling else list(opts.inputs)
        results: Dict[str, Any] = {}
        machine = None
        for first in tqdm(groups, desc="bench", unit="input", disable=not opts.progress, dynamic_ncols=True):
            keys = [(m, r) for m in opts.models for r in runs]
            jobs = []
            for model, run in keys:
                where = dict(roots["astyx"], points=int(first), input="astyx") if opts.scaling else dict(roots[first], input=first)
                where.pop("source")
                jobs.append(dict(base, model=model, backend=run["backend"], precision=run["precision"],
                                 float_precision=auto_float, precision_reason=run["why"], **where))
            for (model, run), fig in zip(keys, _run_group(jobs, opts.frames, logs)):
                machine = fig.pop("machine")
                results.setdefault(first, {}).setdefault(model, {})[variant_name(run["backend"], run["precision"])] = fig
        out: Dict[str, Any] = {"machine": machine}
        out.update({"scaling": results} if opts.scaling else results)
        return out


def result_tables(results: Dict[str, Any]) -> Dict[str, Any]:
    """The ``{INPUT or POINTS: {MODEL: {PRECISION: figures}}}`` part of :func:`run_bench`'s result."""
    if "scaling" in results:
        return results["scaling"]
    return {k: v for k, v in results.items() if k != "machine"}


def ratios(results: Dict[str, Any]) -> Dict[str, Dict[str, float]]:
    """MVFAN / PointPillars median latency per input and precision (where both ran)."""
    out: Dict[str, Dict[str, float]] = {}
    for name, models in result_tables(results).items():
        if "mvfan" in models and "pointpillars" in models:
            for precision, fig in models["mvfan"].items():
                pp = models["pointpillars"].get(precision)
                if pp:
                    out.setdefault(name, {})[precision] = fig["median_ms"] / pp["median_ms"]
    return out


def format_results(results: Dict[str, Any]) -> str:
    """The human-readable tables of :func:`run_bench`'s result."""
    lines: List[str] = []
    scaling = "scaling" in results
    table = result_tables(results)
    if results.get("machine"):
        from mvfan.engine.machine import MachineInfo

        lines.append(f"machine: {MachineInfo(**results['machine']).line()}")
    kernels = sorted({(model, f["kernels"]) for models in table.values() for model, per in models.items() for f in per.values()
                      if f.get("backend", "torch").startswith("torch")})
    lines += [f"layout of {model}: {k}" for model, k in kernels]
    backends = sorted({f["backend"] for models in table.values() for per in models.values() for f in per.values() if "backend" in f})
    if backends:
        lines.append("backends: " + "; ".join(backends))
    width = max([6] + [len(p) + 1 for models in table.values() for per in models.values() for p in per])
    head = f"{'points' if scaling else 'input':<10}{'model':<14}{'prec':<{width}}{'pts':>7}{'median':>9}{'p90':>9}{'FPS':>7}{'peak MB':>9}  stages (median ms)"
    lines.append(head)
    for name, models in table.items():
        for model, precisions in models.items():
            for precision, f in precisions.items():
                fps = 1e3 / f["median_ms"]
                mem = f"{f['peak_mem_mb']:.0f}" if f["peak_mem_mb"] is not None else "n/a"
                stages = " ".join(f"{k}={v:.1f}" for k, v in f["stages_ms"].items())
                lines.append(f"{name:<10}{model:<14}{precision:<{width}}{f['points_mean']:>7.0f}{f['median_ms']:>9.1f}{f['p90_ms']:>9.1f}"
                             f"{fps:>7.1f}{mem:>9}  {stages} | decode_full={f['decode_full_ms']:.1f}")
    if not scaling:
        r = ratios(results)
        if r:
            lines.append("")
            lines.append("MVFAN / PointPillars median latency (same run): " + "; ".join(
                f"{name} {p} {v:.2f}x" for name, per in r.items() for p, v in per.items()))
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Worker entry point: ``python -m mvfan.bench JOB_JSON`` (driven over stdin / stdout, see :func:`serve`);
    ``--plan JOB_JSON`` only builds the inference model (its kernel probe fills the cache)."""
    from mvfan.reliability import quiet_worker_signals

    # The driver decides what a Ctrl-C or SIGTERM means and stops its workers itself (_WorkerProcess.close).
    quiet_worker_signals()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[0] == "--plan":  # build the inference model only: its layout probe fills the cache
        _Worker(dict(json.loads(argv[1]), warmup=0))
        return 0
    serve(json.loads(argv[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
