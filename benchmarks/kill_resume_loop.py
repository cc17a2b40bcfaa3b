"""Kill `mvfan train` with SIGKILL at random moments, resume it until it is done, compare with an uninterrupted run.

    python benchmarks/kill_resume_loop.py --kills 24 [--seed 0] [--epochs 3] [--work DIR]

Trains the tiny MVFAN of tests/support/engine_helpers.py (TINY) on a simulated VoD split (18 training and 6
validation frames, 4 steps an epoch, a checkpoint every 2 steps, validation after every epoch).
The reference run is uninterrupted. Then each launch of the same run is killed, either from outside
after a random delay (wherever it is: start-up, a step, a checkpoint write, a validation) or by the
test hook ``MVFAN_TEST_KILL_AT=step|checkpoint|validation:N`` (mvfan/reliability.py ``kill_point``),
which SIGKILLs the process in the middle of its N-th step, checkpoint write (half a temporary file on
disk) or validation (predictions made, not scored). After every kill both checkpoints are loaded and
checked; the next launch is ``--resume`` (or the original command when no ``last.pt`` was written
yet). When a run completes, its final checkpoint, best checkpoint, metrics and evaluation files must
equal the reference's bit for bit, and a new round starts, until the kills are spent.

Prints a table of kills by phase, torn temporary files, checkpoints checked and found corrupt, and
the final comparison of each round. Exit status 1 when anything differs or a checkpoint is corrupt.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional

import torch

PROJECT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT / "tests"))

from support.engine_helpers import TINY, mvfan_cmd, set_args  # noqa: E402

from mvfan.engine.checkpoint import CheckpointError, load_checkpoint, load_model  # noqa: E402
from mvfan.engine.logging import read_metrics  # noqa: E402
from mvfan.engine.runtime import KILL_ENV  # noqa: E402
from mvfan.sim import write_dataset  # noqa: E402

PHASES = ("start-up", "training step", "checkpoint write", "validation")
AIMS = ("random", "step", "checkpoint", "validation")
AIMED_PHASE = {"step": "training step", "checkpoint": "checkpoint write", "validation": "validation"}
OVERRIDES = ["train.checkpoint_every_steps=2", "train.eval_every_epochs=1"]


@dataclass
class LoopResult:
    kills: Counter = field(default_factory=Counter)  # phase -> kills
    torn: Counter = field(default_factory=Counter)  # phase -> kills that left a torn temporary checkpoint
    checked: int = 0  # checkpoint files loaded after kills
    corrupt: List[str] = field(default_factory=list)
    missed: int = 0  # launches that finished before their kill came
    launches: int = 0
    rounds: List[Dict[str, bool]] = field(default_factory=list)  # per completed round: what equals the reference
    wall_s: float = 0.0

    @property
    def total_kills(self) -> int:
        return sum(self.kills.values())

    @property
    def all_equal(self) -> bool:
        return bool(self.rounds) and all(all(r.values()) for r in self.rounds)


def _train_args(data: Path, out: Path, epochs: int) -> List[str]:
    return ["train", "--config", "vod_mvfan", "--data-root", str(data), "--out", str(out), *set_args(TINY + OVERRIDES),
            "--epochs", str(epochs), "--no-progress"]


def _launch(args: List[str], kill_at: Optional[str] = None) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != KILL_ENV}
    if kill_at:
        env[KILL_ENV] = kill_at
    return subprocess.Popen(mvfan_cmd(*args), cwd=PROJECT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen, timeout: float = 600) -> int:
    _, err = proc.communicate(timeout=timeout)
    if proc.returncode not in (0, -9):
        raise RuntimeError(f"mvfan train exited {proc.returncode}:\n{err[-3000:]}")
    return proc.returncode


def _snapshot(run: Path) -> Dict[str, object]:
    """What a kill may change: the last step logged, last.pt's modification time."""
    last = run / "checkpoints" / "last.pt"
    steps = [int(r.get("step", 0)) for r in read_metrics(run / "metrics.jsonl")]
    return {"step": max(steps, default=0), "mtime": last.stat().st_mtime_ns if last.exists() else None}


def _reference_run(args: List[str], run: Path) -> tuple:
    """Run uninterrupted; returns (seconds before the first logged step, total seconds)."""
    tick = time.perf_counter()
    proc = _launch(args)
    startup = None
    while proc.poll() is None:
        if startup is None and read_metrics(run / "metrics.jsonl"):
            startup = time.perf_counter() - tick
        time.sleep(0.05)
    _finish(proc)
    total = time.perf_counter() - tick
    return (startup if startup is not None else total / 2), total


def _check_checkpoints(run: Path, result: LoopResult) -> Optional[dict]:
    """Load last.pt and best.pt as a user would; count failures. Returns last.pt's state (None when absent)."""
    state = None
    for name in ("last.pt", "best.pt"):
        path = run / "checkpoints" / name
        if not path.exists():
            continue
        result.checked += 1
        try:
            model, _, loaded = load_model(path)
            finite = all(bool(torch.isfinite(v).all()) for v in model.state_dict().values() if v.is_floating_point())
            if not finite or (name == "last.pt" and loaded.get("optimizer") is None):
                raise CheckpointError(f"{path}: non-finite weights or no optimizer state")
        except CheckpointError as err:
            result.corrupt.append(str(err))
            continue
        if name == "last.pt":
            state = loaded
    return state


def _classify(run: Path, before: Dict[str, object], state: Optional[dict]) -> str:
    if list((run / "checkpoints").glob(".*.tmp-*")):
        return "checkpoint write"
    after = _snapshot(run)
    if after == before:
        return "start-up"  # killed before it changed anything in the run folder
    if state is not None and state.get("pending_validation"):
        return "validation"
    return "training step"


def _same_tensors(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same_tensors(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_same_tensors(x, y) for x, y in zip(a, b))
    return a == b


def compare_runs(run: Path, reference: Path) -> Dict[str, bool]:
    """Which parts of a finished run equal the reference bit for bit."""
    last, ref = load_checkpoint(run / "checkpoints" / "last.pt"), load_checkpoint(reference / "checkpoints" / "last.pt")
    best, ref_best = load_checkpoint(run / "checkpoints" / "best.pt"), load_checkpoint(reference / "checkpoints" / "best.pt")
    records = lambda r: [(x["kind"], x["step"], x.get("loss"), x.get("value")) for x in read_metrics(r / "metrics.jsonl")]  # noqa: E731
    evals = lambda r: {p.name: p.read_text() for p in sorted((r / "eval").glob("*.json"))}  # noqa: E731
    return {
        "parameters": _same_tensors(last["model"], ref["model"]),
        "optimizer": _same_tensors(last["optimizer"], ref["optimizer"]) and last["step"] == ref["step"],
        "best.pt": _same_tensors(best["model"], ref_best["model"]) and best["best"] == ref_best["best"],
        "metrics": records(run) == records(reference),
        "eval files": evals(run) == evals(reference),
        "no temporaries": not list((run / "checkpoints").glob(".*.tmp-*")),
    }


def _plan(kills: int, rng: random.Random) -> List[str]:
    """Aims: two fifths random delays, the rest aimed at steps, checkpoint writes and validations."""
    aims = [AIMS[0] if i % 5 in (0, 3) else AIMS[1 + i % 3] for i in range(kills)]
    rng.shuffle(aims)
    return aims


def _print(line: str) -> None:
    print(line, flush=True)


def kill_loop(kills: int, seed: int = 0, epochs: int = 3, work: Optional[Path] = None, aims: Optional[List[str]] = None,
              log: Callable[[str], None] = _print) -> LoopResult:
    """Run the loop (see the module docstring) with ``kills`` SIGKILLs; ``work`` holds data and runs.

    ``aims``: the kills in this order (``random``, or ``step``, ``checkpoint``, ``validation``, each
    optionally with the ``:N`` of ``MVFAN_TEST_KILL_AT``) instead of a shuffled mix of ``kills`` of them.
    """
    rng = random.Random(seed)
    result = LoopResult()
    start = time.perf_counter()
    work = Path(work or tempfile.mkdtemp(prefix="mvfan_kill_loop_"))
    data, reference = work / "data", work / "reference"
    if not data.exists():
        write_dataset("vod", data, 24, seed=1, progress=False, val_fraction=0.25)  # 18 train, 6 val frames
    shutil.rmtree(reference, ignore_errors=True)
    startup_s, run_s = _reference_run(_train_args(data, reference, epochs), reference)
    total_steps = epochs * 4
    log(f"reference run: {run_s:.1f} s, {startup_s:.1f} s of it before the first step")
    plan = list(aims) if aims is not None else _plan(kills, rng)
    while plan:
        run = work / f"round{len(result.rounds)}"
        shutil.rmtree(run, ignore_errors=True)
        while True:
            resume = (run / "checkpoints" / "last.pt").exists()
            args = ["train", "--resume", str(run), "--no-progress"] if resume else _train_args(data, run, epochs)
            aim, _, count = (plan[0] if plan else "").partition(":")
            aim = aim or None
            if aim in AIMED_PHASE:
                kill_at = f"{aim}:{count or rng.randint(1, {'step': 3, 'checkpoint': 2}.get(aim, 1))}"
            else:
                kill_at = None
            before = _snapshot(run)
            left = 1 - int(before["step"]) / total_steps
            tick = time.perf_counter()
            proc = _launch(args, kill_at)
            result.launches += 1
            if aim == "random":  # anywhere in what this launch has left to do, at the latest pace seen
                try:
                    proc.wait(timeout=rng.uniform(0.05, 0.9) * (startup_s + (run_s - startup_s) * left))
                except subprocess.TimeoutExpired:
                    proc.kill()
            if _finish(proc) == 0:
                # The machine's pace changes with its load: rescale the run time from this launch.
                run_s = startup_s + max(time.perf_counter() - tick - startup_s, 0.1) / max(left, 1 / total_steps)
                if aim is not None:
                    result.missed += 1
                    if result.missed > 2 * kills + 5:
                        raise RuntimeError(f"{result.missed} launches finished before their kill came: the plan cannot be carried out")
                break
            plan.pop(0)
            state = _check_checkpoints(run, result)
            phase = AIMED_PHASE.get(aim) or _classify(run, before, state)
            result.kills[phase] += 1
            result.torn[phase] += bool(list((run / "checkpoints").glob(".*.tmp-*")))
            log(f"kill {result.total_kills:3d}: {aim:<10} -> {phase}")
        outcome = compare_runs(run, reference)
        result.rounds.append(outcome)
        log(f"round {len(result.rounds)} finished: " + ", ".join(f"{k} {'ok' if v else 'DIFFERENT'}" for k, v in outcome.items()))
    result.wall_s = time.perf_counter() - start
    return result


def format_table(result: LoopResult) -> str:
    lines = ["| phase killed | kills | torn temporary checkpoint left |", "|---|---|---|"]
    lines += [f"| {phase} | {result.kills[phase]} | {result.torn[phase]} |" for phase in PHASES]
    lines += [f"| **all** | **{result.total_kills}** | {sum(result.torn.values())} |", ""]
    equal = sum(all(r.values()) for r in result.rounds)
    lines += [
        f"launches {result.launches} (of which {result.missed} finished before their kill came), "
        f"checkpoints loaded after kills {result.checked}, corrupt {len(result.corrupt)}",
        f"runs completed {len(result.rounds)}, equal to the uninterrupted run bit for bit (parameters, optimizer, "
        f"best.pt, metrics.jsonl, eval/*.json): {equal} of {len(result.rounds)}",
        f"wall time {result.wall_s:.0f} s",
    ]
    lines += [f"corrupt: {c}" for c in result.corrupt]
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=24, help="SIGKILLs to deliver (default 24)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill plan and delays (default 0)")
    parser.add_argument("--epochs", type=int, default=3, help="epochs of each run, 4 steps each (default 3)")
    parser.add_argument("--work", type=Path, help="folder for the data and runs (default: a new temporary folder)")
    parser.add_argument("--json", type=Path, help="also write the result as JSON")
    args = parser.parse_args(argv)
    result = kill_loop(args.kills, args.seed, args.epochs, args.work)
    print(format_table(result))
    if args.json:
        args.json.write_text(json.dumps({"kills": dict(result.kills), "torn": dict(result.torn), "checked": result.checked,
                                         "corrupt": result.corrupt, "missed": result.missed, "launches": result.launches,
                                         "rounds": result.rounds, "wall_s": result.wall_s}, indent=2))
    return 0 if result.all_equal and not result.corrupt else 1


if __name__ == "__main__":
    sys.exit(main())
