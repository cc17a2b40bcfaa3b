"""Astyx real-data benchmark: train a config on one split, score it on another with the Astyx protocol.

Three subcommands:

``train`` trains ``--config`` once per seed with `mvfan train` (one run folder per seed, resumable:
running the same command again continues an interrupted run and skips a finished one), then runs
the final checkpoint over ``--eval-split`` with `mvfan predict` and scores the detection files with
`mvfan evaluate` under both Astyx protocols (docs/evaluation.md): the default one (correct
geometry) and ``--protocol astyx-rpfa``, the RPFA-Net pipeline the paper's Table 2 was made with,
at both of its overlap sets (Car 3D / BEV 0.5 and 0.7). It writes, under ``--out``:

* ``seed_S/``: the `mvfan train` run (config.yaml, checkpoints/, metrics.jsonl, eval/, tensorboard/),
  ``predictions/``, ``final_eval.json`` / ``final_eval_rpfa.json`` and ``result.json`` (the
  schedule, the final figures, the learning curve and the wall time);
* ``summary.md``: the table per seed with mean and spread; ``curve.png``: the learning curves.

A finished run whose result.json predates the RPFA protocol is scored again from its final
checkpoint (when the checkpoint is still there) by running the same ``train`` command.

``report`` combines several ``--out`` folders (one per variant) into one markdown table beside the
paper's Table 2, with mean and min-max over seeds, and one figure of all learning curves.
A folder given as ``LABEL=FOLDER`` is named LABEL in the table (else by its ablation switches).

``curves`` plots the in-run validations of run folders (``seed_S/``, finished or still training) per
epoch: moderate 3D and BEV AP, R11 and R40, with the paper's Table 2 as reference lines, and prints
the points as a table.

The data root and split names are arguments, so the same commands run the standard split of the
full release (``--train-split train --eval-split val``). Examples (docs/results.md has the runs)::

    python benchmarks/astyx.py train --config astyx_mvfan --data-root ../shared/datasets/astyx_hires2019 \\
        --train-split dev_train --eval-split dev_val --seeds 0,1 --out runs/astyx/mvfan
    python benchmarks/astyx.py train --config astyx_pointpillars ... --epochs 2 \\
        --set train.batch_size=4 --threads 1 --out runs/astyx/pointpillars
    python benchmarks/astyx.py report runs/astyx/pointpillars runs/astyx/pp_mv runs/astyx/pp_fa runs/astyx/mvfan \\
        --markdown runs/astyx/table.md --plot runs/astyx/curves.png
    python benchmarks/astyx.py curves 20ep=runs/astyx/pp_20ep/seed_0 2ep=runs/astyx/pointpillars/seed_0 --plot curves.png
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from mvfan.config import load_config
from mvfan.engine.logging import read_metrics
from mvfan.errors import MvfanError
from mvfan.eval.protocol import metric_at

LEVELS = ("easy", "moderate", "hard")
KINDS = ("3d", "bev")
RPFA_KINDS = ("3d", "bev", "2d")
# The RPFA-Net pipeline's two overlap sets for Car (3D / BEV), as the keys of its evaluation JSON.
RPFA_SETS = (("0.5", "Car"), ("0.7", "Car_strict"))
PROTOCOL_FILES = {"astyx": "final_eval.json", "astyx-rpfa": "final_eval_rpfa.json"}
# The paper's Table 2 (Car AP at IoU 0.5, Astyx, its 75 / 25 split; AP|R11 by the RPFA-Net pipeline, astyx-rpfa).
PAPER = {
    "PointPillars": {"3d": (30.14, 24.06, 21.91), "bev": (45.66, 36.71, 35.30)},
    "MVFAN": {"3d": (45.60, 39.52, 38.53), "bev": (58.68, 50.24, 46.56)},
}
VARIANT_NAMES = {(False, False, False): "PointPillars", (True, True, False): "PP + MV", (True, False, False): "PP + MV w/o PM",
                 (False, False, True): "PP + FA", (True, False, True): "MVFAN w/o PM", (True, True, True): "MVFAN"}


class BenchError(RuntimeError):
    """A failed step, with what to do about it."""


# ---------------------------------------------------------------------------------------- train


def _mvfan(args: Sequence[str], env: Dict[str, str], log: Path) -> float:
    """Run ``python -m mvfan ARGS``, its output both on the terminal and appended to ``log``; the wall seconds."""
    cmd = [sys.executable, "-m", "mvfan", *args]
    # PYTHONSAFEPATH (3.11+): the working directory is not put on sys.path, so a run folder named
    # `mvfan/` beside the command cannot shadow the package.
    env = {**env, "PYTHONSAFEPATH": "1", "PYTHONUNBUFFERED": "1"}
    start = time.perf_counter()
    with open(log, "a", encoding="utf-8") as fh:
        fh.write(f"$ {' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        assert proc.stdout is not None
        for line in proc.stdout:
            sys.stdout.write(line)
            sys.stdout.flush()
            fh.write(line)
            fh.flush()
        code = proc.wait()
    if code != 0:
        how = f"was killed by signal {-code}" + (" (SIGKILL: out of memory?)" if code == -9 else "") if code < 0 else f"exited with status {code}"
        raise BenchError(f"`{' '.join(cmd)}` {how}; its output is in {log}. The same command again resumes the run from its last checkpoint")
    return time.perf_counter() - start


def _figures(metrics: dict, recalls: Sequence[str] = ("r11", "r40"), entry: str = "Car",
             kinds: Sequence[str] = KINDS) -> Dict[str, Dict[str, Dict[str, float]]]:
    """``{kind: {level: {r11, r40}}}`` of an Astyx evaluation JSON (``entry``: ``Car`` or, astyx-rpfa, ``Car_strict``)."""
    try:
        return {k: {lv: {r: metric_at(metrics, f"{lv}.{entry}.{k}.{r}") for r in recalls} for lv in LEVELS} for k in kinds}
    except MvfanError as err:
        raise BenchError(f"not an Astyx evaluation result ({err}); is the config an Astyx one?") from None


def score_final(args: argparse.Namespace, run: Path, env: Dict[str, str], log: Path):
    """Predict the eval split with the run's final checkpoint and score it under both Astyx protocols.

    Returns ``(final, final_rpfa, wall_s)``: the default protocol's ``{kind: {level: {r11, r40}}}``
    and the RPFA-Net pipeline's ``{"iou_0.5" | "iou_0.7": {kind: ...}}`` with kinds 3d, bev and 2d.
    """
    # The final checkpoint (not best.pt: picking by the evaluation split would flatter the figures).
    pred = run / "predictions"
    ckpt = run / "checkpoints" / "last.pt"
    wall = _mvfan(["predict", "--checkpoint", str(ckpt), "--data-root", args.data_root, "--split", args.eval_split,
                   "--out", str(pred), "--overwrite", "--no-progress"], env, log)
    docs = {}
    for protocol, name in PROTOCOL_FILES.items():
        path = run / name
        wall += _mvfan(["evaluate", "--dataset", "astyx", "--data-root", args.data_root, "--split", args.eval_split,
                        "--pred-dir", str(pred), "--protocol", protocol, "--json", str(path)], env, log)
        docs[protocol] = json.loads(path.read_text(encoding="utf-8"))
    rpfa = {f"iou_{thr}": _figures(docs["astyx-rpfa"], entry=entry, kinds=RPFA_KINDS) for thr, entry in RPFA_SETS}
    return _figures(docs["astyx"]), rpfa, wall


def _write_result(path: Path, result: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def train_seed(args: argparse.Namespace, seed: int, env: Dict[str, str]) -> dict:
    run = Path(args.out) / f"seed_{seed}"
    result_path = run / "result.json"
    log = Path(args.out) / f"seed_{seed}.log"
    if result_path.is_file():
        result = json.loads(result_path.read_text(encoding="utf-8"))
        if "final_rpfa" in result:
            print(f"astyx: {run} is finished ({result_path}); skipped")
        elif (run / "checkpoints" / "last.pt").is_file():
            print(f"astyx: {run} is finished but not scored with the RPFA-Net protocol; scoring its final checkpoint again")
            result["final"], result["final_rpfa"], _ = score_final(args, run, env, log)
            result.pop("final_openpcdet_compat", None)  # the old height-filter-only mode
            _write_result(result_path, result)
        else:
            print(f"astyx: {run} is finished, without RPFA-Net figures and without its checkpoint; left as it is")
        return result
    if (run / "checkpoints" / "last.pt").is_file():
        cmd = ["train", "--resume", str(run)]
        print(f"astyx: continuing {run}")
    else:
        cmd = ["train", "--config", args.config, "--data-root", args.data_root, "--out", str(run), "--overwrite",
               "--set", f"data.train_split={args.train_split}", "--set", f"data.val_split={args.eval_split}",
               "--set", f"train.seed={seed}"]
        if args.epochs is not None:
            cmd += ["--epochs", str(args.epochs)]
        if args.max_steps is not None:
            cmd += ["--max-steps", str(args.max_steps)]
        for item in args.set:
            cmd += ["--set", item]
    if args.num_workers is not None:
        cmd += ["--num-workers", str(args.num_workers)]
    if args.no_progress:
        cmd.append("--no-progress")
    wall_train = _mvfan(cmd, env, log)
    final, final_rpfa, wall_eval = score_final(args, run, env, log)

    records = read_metrics(run / "metrics.jsonl")
    cfg = load_config(str(run / "config.yaml"))
    train_rec = [r for r in records if r.get("kind") == "train"]
    val_rec = [r for r in records if r.get("kind") == "val"]
    if not val_rec:
        raise BenchError(f"{run / 'metrics.jsonl'} holds no validation record; did the run finish?")
    result = {
        "config": args.config, "seed": seed, "data_root": str(args.data_root),
        "train_split": cfg.data.train_split, "eval_split": cfg.data.val_split,
        "switches": [cfg.model.multi_view, cfg.model.positional_map, cfg.model.radar_assisted],
        "schedule": {k: getattr(cfg.train, k) for k in ("epochs", "max_steps", "batch_size", "micro_batch_size", "lr", "precision")},
        # What the run computed with (precision auto resolved, kernels, the machines of each session): RUN_DIR/runtime.json.
        "runtime": _runtime(run),
        "steps": int(val_rec[-1]["step"]),
        "train_time_s": float(val_rec[-1]["time_s"]),  # training + in-run validations, over resumes
        "wall_s_this_call": round(wall_train + wall_eval, 1),
        "threads": env.get("OMP_NUM_THREADS", "default"),
        "final": final,
        "final_rpfa": final_rpfa,
        # The in-run validation of the last step equals `final` (same weights) under the default protocol: a check.
        "final_in_run_moderate_3d_r11": float(val_rec[-1]["value"]),
        "in_run_protocol": val_rec[-1].get("protocol", "astyx"),
        "curve": [{"step": r["step"], "epoch": r["epoch"], "time_s": r["time_s"],
                   **{f"{lv}_{k}_{rc}": v[rc] for k, levels in _figures(r["metrics"]).items() for lv, v in levels.items()
                      for rc in ("r11", "r40")}}
                  for r in val_rec],
        "loss": [{"step": r["step"], "total": (r.get("loss") or {}).get("total"),
                  **{f"loss_{k}": v for k, v in (r.get("loss") or {}).items() if k != "total"}} for r in train_rec],
    }
    _write_result(result_path, result)
    return result


def _precisions(group: Sequence[Dict]) -> str:
    """The precision the seeds ran in: the resolved one (``auto`` chose it) where runtime.json recorded it."""
    names = sorted({(r.get("runtime") or {}).get("precision") or r["schedule"]["precision"] for r in group})
    return " / ".join(names)


def _runtime(run: Path) -> Optional[Dict]:
    """The run's runtime.json (precision, kernel plan, machines), or None for runs older than it."""
    try:
        record = json.loads((run / "runtime.json").read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def cmd_train(args: argparse.Namespace) -> None:
    root = Path(args.data_root)
    if not (root / "radar_6455").is_dir():
        raise BenchError(f"--data-root {root}: no radar_6455/ folder; expected the Astyx release folder (dataset_astyx_hires2019)")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise BenchError(f"--seeds {args.seeds!r}: expected comma-separated integers, e.g. 0,1") from None
    if not seeds:
        raise BenchError("--seeds: give at least one seed")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if args.threads:
        env.update(OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    for seed in seeds:
        train_seed(args, seed, env)
    print(write_report([args.out], Path(args.out) / "summary.md", Path(args.out) / "curve.png", per_seed=True))


# ---------------------------------------------------------------------------------------- report


def _labelled(out: str) -> Tuple[Optional[str], Path]:
    """``LABEL=FOLDER`` or ``FOLDER``: the label (None: named by its switches) and the folder."""
    label, sep, folder = out.partition("=")
    return (label, Path(folder)) if sep and label and not Path(out).exists() else (None, Path(out))


def load_results(out: str) -> List[dict]:
    label, folder = _labelled(out)
    results = [json.loads(p.read_text(encoding="utf-8")) for p in sorted(folder.glob("seed_*/result.json"))]
    if not results:
        raise BenchError(f"{folder}: no seed_*/result.json; run `astyx.py train --out {folder}` first")
    if label:
        for r in results:
            r["label"] = label
    return results


def variant_name(result: dict) -> str:
    return result.get("label") or VARIANT_NAMES.get(tuple(result["switches"]), result["config"])


def _mean_spread(values: List[float]) -> str:
    mean = statistics.fmean(values)
    if len(values) == 1:
        return f"{mean:.2f}"
    return f"{mean:.2f} ({min(values):.2f}-{max(values):.2f})"


# The report's tables: (title, figures of a result (None where it has none), recall, beside the paper's Table 2).
TABLES = (
    ("AP|R11, default protocol (correct geometry), Car 3D / BEV at IoU 0.5", lambda r: r["final"], "r11", True),
    ("AP|R40, default protocol (correct geometry), Car 3D / BEV at IoU 0.5", lambda r: r["final"], "r40", False),
    ("AP|R11, RPFA-Net pipeline (`--protocol astyx-rpfa`, the paper's), Car 3D / BEV at 0.5",
     lambda r: r.get("final_rpfa", {}).get("iou_0.5"), "r11", True),
    ("AP|R40, RPFA-Net pipeline, Car 3D / BEV at 0.5", lambda r: r.get("final_rpfa", {}).get("iou_0.5"), "r40", False),
    ("AP|R11, RPFA-Net pipeline, Car 3D / BEV at 0.7", lambda r: r.get("final_rpfa", {}).get("iou_0.7"), "r11", False),
    ("AP|R40, RPFA-Net pipeline, Car 3D / BEV at 0.7", lambda r: r.get("final_rpfa", {}).get("iou_0.7"), "r40", False),
)


def _row(name: str, results: List[dict], figures, metric: str) -> str:
    """One table row; "-" where a result has no such figures (scored before the RPFA-Net protocol)."""
    have = [figures(r) for r in results]
    cells = [_mean_spread([f[k][lv][metric] for f in have]) if all(f is not None for f in have) else "-"
             for k in KINDS for lv in LEVELS]
    hours = statistics.fmean(r["train_time_s"] for r in results) / 3600
    seeds = ",".join(str(r["seed"]) for r in results)
    return f"| {name} | {seeds} | " + " | ".join(cells) + f" | {hours:.2f} |"


def verdict(baseline: List[dict], model: List[dict], figures=lambda r: r["final"]) -> str:
    """Whether ``model`` beats ``baseline`` on moderate 3D AP|R11 beyond the seed spread: its worst
    seed above the baseline's best (the two ranges do not overlap)."""
    a = [figures(r)["3d"]["moderate"]["r11"] for r in baseline]
    b = [figures(r)["3d"]["moderate"]["r11"] for r in model]
    gap = statistics.fmean(b) - statistics.fmean(a)
    names = f"{variant_name(model[0])} vs {variant_name(baseline[0])}"
    if min(b) > max(a):
        return (f"{variant_name(model[0])} beats {variant_name(baseline[0])} on moderate 3D AP|R11 beyond the seed spread: "
                f"+{gap:.2f} (worst seed {min(b):.2f} > best seed {max(a):.2f})")
    return (f"not beyond the seed spread ({names}): mean difference {gap:+.2f}; ranges "
            f"{min(b):.2f}-{max(b):.2f} and {min(a):.2f}-{max(a):.2f} overlap or are reversed")


def write_report(outs: Sequence[str], markdown: Optional[Path], plot: Optional[Path], *, per_seed: bool = False) -> str:
    groups = [load_results(o) for o in outs]
    head = ("| variant | seeds | 3D easy | 3D moderate | 3D hard | BEV easy | BEV moderate | BEV hard | train h / seed |\n"
            "|---|---|---|---|---|---|---|---|---|")
    lines = []
    first = groups[0][0]
    lines.append(f"Astyx Car AP (%), trained on `{first['train_split']}`, scored on `{first['eval_split']}`; "
                 "mean over seeds (min-max in brackets); the final checkpoint of each run, under both Astyx "
                 "protocols (docs/evaluation.md).\n")
    for title, figures, metric, paper_rows in TABLES:
        lines += [f"**{title}**\n", head]
        for group in groups:
            lines.append(_row(variant_name(group[0]), group, figures, metric))
            if per_seed and len(group) > 1:
                lines += [_row(f"{variant_name(r)}, seed {r['seed']}", [r], figures, metric) for r in group]
        if paper_rows:
            for name, paper in PAPER.items():
                cells = [f"{v:.2f}" for k in KINDS for v in paper[k]]
                lines.append(f"| {name} (paper, Table 2) | | " + " | ".join(cells) + " | |")
        lines.append("")
    missing = [f"{variant_name(r)} seed {r['seed']}" for g in groups for r in g if "final_rpfa" not in r]
    if missing:
        lines += [f"No RPFA-Net figures (\"-\") for {', '.join(missing)}: scored before that protocol; running `astyx.py "
                  "train` again on the folder scores the final checkpoint where it is still there.", ""]
    lines.append("Schedules:\n")
    for group in groups:
        s = group[0]["schedule"]
        lines.append(f"* {variant_name(group[0])} (`{group[0]['config']}`): {s['epochs']} epochs"
                     + (f", capped at {s['max_steps']} steps" if s["max_steps"] else "")
                     + f" ({group[0]['steps']} steps), batch {s['batch_size']}"
                     + (f" in micro-batches of {s['micro_batch_size']}" if s["micro_batch_size"] else "")
                     + f", peak lr {s['lr']}, {_precisions(group)}, {' / '.join(sorted({str(r['threads']) for r in group}))} thread(s) per run")
    by_name = {variant_name(g[0]): g for g in groups}
    if "PointPillars" in by_name and "MVFAN" in by_name:
        pp, mv = by_name["PointPillars"], by_name["MVFAN"]
        lines += ["", "Verdict (default protocol): " + verdict(pp, mv)]
        if all("final_rpfa" in r for r in pp + mv):
            lines.append("Verdict (RPFA-Net pipeline, 0.5): " + verdict(pp, mv, lambda r: r["final_rpfa"]["iou_0.5"]))
    text = "\n".join(lines) + "\n"
    if markdown is not None:
        markdown.write_text(text, encoding="utf-8")
    if plot is not None:
        plot_curves(groups, plot)
    return text


def plot_curves(groups: List[List[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_ap, ax_loss) = plt.subplots(1, 2, figsize=(11, 4))
    for gi, group in enumerate(groups):
        color = f"C{gi}"
        for si, r in enumerate(group):
            label = f"{variant_name(r)} s{r['seed']}"
            style = "-" if si == 0 else "--"
            ax_ap.plot([c["epoch"] for c in r["curve"]], [c["moderate_3d_r11"] for c in r["curve"]], style, marker="o",
                       color=color, label=label)
            steps = [x["step"] for x in r["loss"] if x["total"] is not None]
            losses = [x["total"] for x in r["loss"] if x["total"] is not None]
            ax_loss.plot(steps, losses, style, color=color, label=label)
    ax_ap.set(xlabel="epoch", ylabel="moderate 3D AP|R11 (%)", title="validation")
    ax_loss.set(xlabel="optimizer step", ylabel="total loss", title="training", yscale="log")
    ax_ap.grid(alpha=0.3)
    ax_loss.grid(alpha=0.3)
    ax_loss.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


CURVE_PANELS = (("3d", "r11"), ("bev", "r11"), ("3d", "r40"), ("bev", "r40"))


def read_curve(run: Path) -> List[dict]:
    """The in-run validations of a run folder (finished or not), from its metrics.jsonl: epoch, step, time and
    the moderate 3D / BEV AP|R11 and R40 under the protocol it validated with."""
    path = run / "metrics.jsonl"
    if not path.is_file():
        raise BenchError(f"{run}: no metrics.jsonl; give a run folder (the seed_S/ of `astyx.py train`, or `mvfan train --out`)")
    curve = []
    for r in read_metrics(path):
        if r.get("kind") != "val":
            continue
        fig = _figures(r["metrics"])
        curve.append({"epoch": r["epoch"], "step": r["step"], "time_s": r["time_s"], "protocol": r.get("protocol", "astyx"),
                      **{f"{k}_{rc}": fig[k]["moderate"][rc] for k, rc in CURVE_PANELS}})
    return curve


def write_curves(runs: Sequence[str], plot: Path, markdown: Optional[Path] = None) -> str:
    """Learning curves (moderate 3D and BEV, R11 and R40) of several run folders, with the paper's Table 2 as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = []
    for item in runs:
        label, folder = _labelled(item)
        curves.append((label or folder.name, folder, read_curve(folder)))
    lines = ["| run | epoch | step | 3D R11 | BEV R11 | 3D R40 | BEV R40 | hours |", "|---|---|---|---|---|---|---|---|"]
    for label, _, curve in curves:
        lines += [f"| {label} | {c['epoch']} | {c['step']} | " + " | ".join(f"{c[f'{k}_{rc}']:.2f}" for k, rc in CURVE_PANELS)
                  + f" | {c['time_s'] / 3600:.2f} |" for c in curve]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True)
    for (kind, recall), ax in zip(CURVE_PANELS, axes.flat):
        for i, (label, _, curve) in enumerate(curves):
            ax.plot([c["epoch"] for c in curve], [c[f"{kind}_{recall}"] for c in curve], marker="o", ms=3, color=f"C{i}", label=label)
        if recall == "r11":  # the paper gives AP|R11 only, by the RPFA-Net pipeline
            for j, (name, paper) in enumerate(PAPER.items()):
                ax.axhline(paper[kind][1], color="0.4", ls="--" if j == 0 else ":", lw=1,
                           label=f"{name}, paper (RPFA-Net pipeline)")
        ax.set(title=f"moderate {kind.upper()} AP|{recall.upper()} (%), dev_val", ylabel="AP (%)")
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("epoch")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(plot, dpi=110)
    plt.close(fig)
    text = "\n".join(lines) + "\n"
    if markdown is not None:
        markdown.write_text(text, encoding="utf-8")
    return text


def cmd_curves(args: argparse.Namespace) -> None:
    print(write_curves(args.runs, Path(args.plot), Path(args.markdown) if args.markdown else None))


def cmd_report(args: argparse.Namespace) -> None:
    text = write_report(args.outs, Path(args.markdown) if args.markdown else None, Path(args.plot) if args.plot else None,
                        per_seed=args.per_seed)
    print(text)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train a config per seed and score the final checkpoint on the evaluation split")
    t.add_argument("--config", required=True, help="built-in config name (astyx_mvfan, astyx_pointpillars, astyx_pp_mv, astyx_pp_fa) or YAML file")
    t.add_argument("--data-root", required=True, help="the Astyx release folder (dataset_astyx_hires2019)")
    t.add_argument("--train-split", default="train", help="split trained on (default train; dev_train inside train)")
    t.add_argument("--eval-split", default="val", help="split scored, also the in-run validation split (default val; dev_val)")
    t.add_argument("--seeds", default="0", help="comma-separated seeds, one run each (default 0)")
    t.add_argument("--epochs", type=int, default=None, help="default: the config's train.epochs (the paper's 80)")
    t.add_argument("--max-steps", type=int, default=None, help="cap the schedule at N optimizer steps")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override for mvfan train (repeatable)")
    t.add_argument("--threads", type=int, default=0, help="OMP/MKL threads per run (default: torch's choice)")
    t.add_argument("--num-workers", type=int, default=None, help="DataLoader workers (default: the config's)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar in mvfan train")
    t.add_argument("--out", required=True, help="folder of this variant's runs (seed_S/ each)")
    t.set_defaults(func=cmd_train)
    r = sub.add_parser("report", help="one table (and figure) of several variants' folders, beside the paper's Table 2")
    r.add_argument("outs", nargs="+", metavar="[LABEL=]OUT", help="--out folders of `astyx.py train`; LABEL= names a row")
    r.add_argument("--markdown", default=None, help="also write the table to this file")
    r.add_argument("--plot", default=None, help="write the learning curves to this PNG")
    r.add_argument("--per-seed", action="store_true", help="one row per seed as well")
    r.set_defaults(func=cmd_report)
    c = sub.add_parser("curves", help="learning curves of run folders (finished or still training) from their in-run validations")
    c.add_argument("runs", nargs="+", metavar="[LABEL=]RUN_DIR", help="run folders (seed_S/ of `astyx.py train`, or `mvfan train --out`)")
    c.add_argument("--plot", required=True, help="the PNG to write: moderate 3D and BEV AP, R11 and R40, per epoch")
    c.add_argument("--markdown", default=None, help="also write the table of validation points to this file")
    c.set_defaults(func=cmd_curves)
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except (BenchError, MvfanError) as err:
        print(f"astyx: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
