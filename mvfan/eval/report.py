"""Readable tables of protocol results."""

from __future__ import annotations

from typing import List

from mvfan.eval.protocol import ProtocolResult

REGION_TITLES = {"entire_area": "Entire annotated area", "driving_corridor": "Driving corridor"}
PROTOCOL_TITLES = {
    "vod": "VoD devkit as maintained (main branch, = OpenPCDet)",
    "vod-devkit-1.0.3": "vod-tudelft 1.0.3, with its +0.01 rad / +0.01 px detection offsets",
    "astyx": "correct geometry, IoU 0.5",
    "astyx-rpfa": "the RPFA-Net pipeline, its geometry errors included",
}
METRIC_TITLES = {"3d": "3D", "bev": "BEV", "2d": "2D", "aos": "AOS"}


def _cell(entry: dict) -> str:
    return f"{entry['r11']:6.2f} ({entry['r40']:6.2f})"


def _title(result: ProtocolResult, dataset: str) -> str:
    return (f"{dataset} evaluation, protocol {result.protocol} ({PROTOCOL_TITLES.get(result.protocol, result.protocol)}), "
            f"{result.num_frames} frames. AP|R11 (AP|R40), percent.")


def format_vod(result: ProtocolResult) -> str:
    lines: List[str] = [_title(result, "VoD")]
    for region, classes in result.metrics.items():
        metrics = list(next(iter(classes.values())))
        lines += ["", REGION_TITLES.get(region, region),
                  f"{'class':<11}{'GT':>6}  " + "  ".join(f"{METRIC_TITLES[m]:^15}" for m in metrics)]
        for cls, entry in classes.items():
            gt = "" if cls == "mAP" else str(result.num_valid_gt[region][cls])
            lines.append(f"{cls:<11}{gt:>6}  " + "  ".join(_cell(entry[m]) for m in metrics))
    lines += [f"note: {n}" for n in result.notes]
    return "\n".join(lines)


def format_astyx(result: ProtocolResult) -> str:
    """One row per level and class entry; ``astyx-rpfa`` adds the 2D column and the ``Car_strict`` rows."""
    first = next(iter(result.metrics.values()))
    keys = list(first)
    metrics = list(first[keys[0]])
    width = max(len(k) for k in keys) + 2
    lines: List[str] = [_title(result, "Astyx")]
    if result.protocol == "astyx-rpfa":
        lines.append("overlaps 3D / BEV / 2D: Car 0.5 / 0.5 / 0.7, Car_strict 0.7 / 0.7 / 0.7 (OpenPCDet's two sets)")
    lines.append(f"{'level':<10}{'class':<{width}}{'GT':>6}  " + "  ".join(f"{METRIC_TITLES[m]:^15}" for m in metrics))
    for level, per_class in result.metrics.items():
        for key in keys:
            entry = per_class[key]
            cells = "  ".join(_cell(entry[m]) for m in metrics)
            lines.append(f"{level:<10}{key:<{width}}{result.num_valid_gt[level][key]:>6}  {cells}")
    lines += [f"note: {n}" for n in result.notes]
    return "\n".join(lines)


def format_result(result: ProtocolResult) -> str:
    return format_astyx(result) if result.protocol.startswith("astyx") else format_vod(result)
