"""Cross-check `mvfan evaluate` against the official VoD devkit on the same files.

The devkit (pip package `vod-tudelft`, folder `vod/evaluation`) needs numba, which mvfan does
not depend on, so it runs in its own interpreter: give that Python and the devkit's evaluation
folder. Prints both results side by side and the largest difference.

    python benchmarks/vod_devkit_crosscheck.py --devkit-python /tmp/devkit-venv/bin/python \
        --devkit-dir /path/to/site-packages/vod/evaluation --data-root ROOT --pred-dir DIR

The only intended difference is the rotated IoU: the devkit's float32 kernel against mvfan's
exact overlap, so an occasional last-digit difference can come from a pair the kernel gets wrong.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

RUNNER = r'''
import json, shutil, sys, tempfile, types, importlib.util, pathlib
devkit, labels, preds, out = sys.argv[1:5]
pkg = pathlib.Path(tempfile.mkdtemp()) / "vodeval"
pkg.mkdir()
for name in ("kitti_official_evaluate.py", "evaluation_common.py", "rotate_iou_cpu.py"):
    shutil.copy(pathlib.Path(devkit) / name, pkg / name)
(pkg / "__init__.py").write_text("")
sys.path.insert(0, str(pkg.parent))
from vodeval import evaluation_common as kitti
from vodeval.kitti_official_evaluate import get_official_eval_result
ids = sorted(p.stem for p in pathlib.Path(preds).glob("*.txt"))
dt = kitti.get_label_annotations(preds, ids)
gt = kitti.get_label_annotations(labels, ids)
res = {}
res.update(get_official_eval_result(gt, dt, [0, 1, 2], custom_method=0))
res.update(get_official_eval_result(gt, dt, [0, 1, 2], custom_method=3))
json.dump({k: {n: float(v) for n, v in d.items()} for k, d in res.items()}, open(out, "w"))
'''


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devkit-python", required=True, help="a Python with numpy and numba")
    ap.add_argument("--devkit-dir", required=True, help="the devkit's vod/evaluation folder")
    ap.add_argument("--data-root", required=True, help="VoD root holding training/label_2 and ImageSets")
    ap.add_argument("--split", default="val")
    ap.add_argument("--pred-dir", required=True)
    args = ap.parse_args()

    from mvfan.eval.run import evaluate_prediction_dir

    ours = evaluate_prediction_dir("vod", args.data_root, args.pred_dir, split=args.split).metrics
    labels = Path(args.data_root) / "training" / "label_2"
    with tempfile.TemporaryDirectory() as tmp:
        runner, out = Path(tmp) / "runner.py", Path(tmp) / "devkit.json"
        runner.write_text(RUNNER)
        subprocess.run([args.devkit_python, str(runner), args.devkit_dir, str(labels), args.pred_dir, str(out)],
                       check=True, stdout=subprocess.DEVNULL)
        theirs = json.loads(out.read_text())
    worst = 0.0
    print(f"{'region':<18}{'metric':<16}{'devkit':>12}{'mvfan':>12}")
    for region, key in (("entire_area", "entire_area"), ("driving_corridor", "roi")):
        for cls in ("Car", "Pedestrian", "Cyclist"):
            for metric in ("3d", "bev", "aos"):
                official = theirs[key][f"{cls}_{metric}_all"]
                mine = ours[region][cls][metric]["r11"]
                worst = max(worst, abs(official - mine))
                print(f"{region:<18}{cls + ' ' + metric:<16}{official:12.6f}{mine:12.6f}")
    print(f"largest difference: {worst:.2e} (AP|R11, percent)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
