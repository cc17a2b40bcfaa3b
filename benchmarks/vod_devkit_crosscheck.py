"""Cross-check `mvfan evaluate` against the official VoD devkit on the same files, both definitions.

The devkit is the `vod-tudelft` 1.0.3 package (folder `vod/evaluation`) run twice: as shipped,
against `mvfan evaluate --vod-devkit-1.0.3`, and with the three `+ 0.01` of its
`calculate_iou_partly` removed (what its main branch holds since December 2022), against the
default `mvfan evaluate`. It needs numba, which mvfan does not depend on, so it can run in another
interpreter: give that Python (default: this one). Prints the figures side by side, the largest
difference of each pair, and how far the two definitions lie apart.

    python benchmarks/vod_devkit_crosscheck.py --data-root ROOT --pred-dir DIR [--split val] \
        [--devkit-python /tmp/devkit-venv/bin/python] [--devkit-dir .../site-packages/vod/evaluation]

The functions above main() use only the standard library and numpy: this file is also the runner
inside the devkit's interpreter, and tests/test_vod_devkit.py calls them in-process.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import inspect
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

CLASSES = ("Car", "Pedestrian", "Cyclist")
# mvfan's metric name -> the devkit's pr_detail_dict key (precision arrays [class, difficulty, overlap set, 41]).
METRICS = {"3d": "3d", "bev": "bev", "2d": "bbox", "aos": "aos"}
REGIONS = {"entire_area": 0, "driving_corridor": 3}  # the devkit's custom_method
DEVKIT_FILES = ("kitti_official_evaluate.py", "evaluation_common.py", "rotate_iou_cpu.py")
VARIANTS = ("vod-devkit-1.0.3", "vod")  # the package as shipped; its main branch


def find_devkit_dir() -> Path:
    """The installed package's vod/evaluation folder, found without importing ``vod`` (its __init__ needs k3d)."""
    spec = importlib.util.find_spec("vod")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("vod-tudelft is not installed (pip install numba vod-tudelft==1.0.3)")
    return Path(list(spec.submodule_search_locations)[0]) / "evaluation"


def load_devkit(devkit_dir: Path, workdir: Path):
    """The devkit's evaluation modules (kitti_official_evaluate, evaluation_common), copied to a package of their own."""
    pkg = Path(workdir) / "vod_devkit_evaluation"
    pkg.mkdir(parents=True, exist_ok=True)
    for name in DEVKIT_FILES:
        shutil.copy(Path(devkit_dir) / name, pkg / name)
    (pkg / "__init__.py").write_text("")
    for name in [m for m in sys.modules if m == pkg.name or m.startswith(pkg.name + ".")]:
        del sys.modules[name]  # a copy loaded from another folder before
    sys.path.insert(0, str(pkg.parent))
    try:
        official = importlib.import_module("vod_devkit_evaluation.kitti_official_evaluate")
        common = importlib.import_module("vod_devkit_evaluation.evaluation_common")
    finally:
        sys.path.remove(str(pkg.parent))
    return official, common


def main_branch_iou(official):
    """``calculate_iou_partly`` with its three ``+ 0.01`` removed: the devkit's main branch."""
    source = inspect.getsource(official.calculate_iou_partly)
    shifts = ('(a["bbox"] + 0.01)', '(a["rotation_y"] + 0.01)')
    found = [source.count(s) for s in shifts]
    if found != [1, 2]:
        raise RuntimeError(f"calculate_iou_partly is not vod-tudelft 1.0.3's: expected the +0.01 on bbox once and on "
                           f"rotation_y twice, found {found}")
    for s in shifts:
        source = source.replace(s, s.replace(" + 0.01", ""))
    namespace = dict(vars(official))
    exec(compile(source, f"<main branch of {official.__file__}>", "exec"), namespace)
    return namespace["calculate_iou_partly"]


def devkit_results(official, common, labels: Path, preds: Path, ids, variant: str) -> dict:
    """``{region: {class: {metric: {r11, r40}}}}`` of the devkit on these files; ``variant`` from VARIANTS."""
    shipped = official.calculate_iou_partly
    if variant == "vod":
        official.calculate_iou_partly = main_branch_iou(official)
    try:
        dt = common.get_label_annotations(str(preds), list(ids))
        gt = common.get_label_annotations(str(labels), list(ids))
        out = {}
        for region, method in REGIONS.items():
            detail = {}
            summary = official.get_official_eval_result(gt, dt, [0, 1, 2], pr_detail_dict=detail, custom_method=method)
            out[region] = {}
            for ci, cls in enumerate(CLASSES):
                out[region][cls] = {m: {"r11": float(official.get_m_ap(detail[k][ci, 0, 1])),
                                        "r40": float(official.get_m_ap_r40(detail[k][ci, 0, 1]))} for m, k in METRICS.items()}
                # The precision arrays give the devkit's own summary figures.
                key = "entire_area" if method == 0 else "roi"
                assert abs(summary[key][f"{cls}_3d_all"] - out[region][cls]["3d"]["r11"]) < 1e-12
        return out
    finally:
        official.calculate_iou_partly = shipped


def _run_devkit(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        official, common = load_devkit(Path(args.devkit_dir) if args.devkit_dir else find_devkit_dir(), Path(tmp))
        ids = sorted(p.stem for p in Path(args.pred_dir).glob("*.txt"))
        result = {v: devkit_results(official, common, Path(args.labels), Path(args.pred_dir), ids, v) for v in VARIANTS}
    Path(args.devkit_json).write_text(json.dumps(result))
    return 0


def _largest(a: dict, b: dict) -> float:
    return max(abs(a[r][c][m][k] - b[r][c][m][k]) for r in REGIONS for c in CLASSES for m in METRICS for k in ("r11", "r40"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devkit-python", default=sys.executable, help="a Python with numpy, numba and vod-tudelft 1.0.3 (default: this one)")
    ap.add_argument("--devkit-dir", help="the devkit's vod/evaluation folder (default: found in the devkit Python)")
    ap.add_argument("--data-root", help="VoD root holding training/label_2 and ImageSets")
    ap.add_argument("--split", default="val")
    ap.add_argument("--pred-dir", required=True)
    ap.add_argument("--labels", help=argparse.SUPPRESS)  # runner mode
    ap.add_argument("--devkit-json", help=argparse.SUPPRESS)  # runner mode: write the devkit's figures here
    args = ap.parse_args(argv)
    if args.devkit_json:
        return _run_devkit(args)
    if not args.data_root:
        ap.error("--data-root is required")

    from mvfan.datasets.evaluate import evaluate_prediction_dir

    ours = {v: evaluate_prediction_dir("vod", args.data_root, args.pred_dir, split=args.split, protocol=v).metrics for v in VARIANTS}
    labels = Path(args.data_root) / "training" / "label_2"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "devkit.json"
        cmd = [args.devkit_python, __file__, "--pred-dir", args.pred_dir, "--labels", str(labels), "--devkit-json", str(out)]
        if args.devkit_dir:
            cmd += ["--devkit-dir", args.devkit_dir]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        theirs = json.loads(out.read_text())
    print(f"{'region':<18}{'figure':<20}" + "".join(f"{h:>12}" for h in ("devkit main", "mvfan", "devkit 1.0.3", "mvfan 1.0.3")))
    for region in REGIONS:
        for cls in CLASSES:
            for metric in METRICS:
                for recall in ("r11", "r40"):
                    cells = [theirs["vod"], ours["vod"], theirs["vod-devkit-1.0.3"], ours["vod-devkit-1.0.3"]]
                    values = "".join(f"{c[region][cls][metric][recall]:12.4f}" for c in cells)
                    print(f"{region:<18}{cls + ' ' + metric + ' ' + recall:<20}{values}")
    n = len(REGIONS) * len(CLASSES) * len(METRICS) * 2
    print(f"largest difference over {n} figures (AP, percent): default vs devkit main {_largest(ours['vod'], theirs['vod']):.2e}; "
          f"--vod-devkit-1.0.3 vs devkit 1.0.3 {_largest(ours['vod-devkit-1.0.3'], theirs['vod-devkit-1.0.3']):.2e}; "
          f"the two definitions apart by up to {_largest(ours['vod'], ours['vod-devkit-1.0.3']):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
