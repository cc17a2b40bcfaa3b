"""Readable tables of protocol results."""

from __future__ import annotations

from typing import List

from mvfan.eval.protocol import ProtocolResult

REGION_TITLES = {"entire_area": "Entire annotated area", "driving_corridor": "Driving corridor"}


def _cell(entry: dict) -> str:
    return f"{entry['r11']:6.2f} ({entry['r40']:6.2f})"


def format_vod(result: ProtocolResult) -> str:
    lines: List[str] = [f"VoD evaluation, {result.num_frames} frames. AP|R11 (AP|R40), percent."]
    for region, classes in result.metrics.items():
        lines += ["", REGION_TITLES.get(region, region), f"{'class':<11}{'GT':>6}  {'3D':^15}  {'BEV':^15}  {'AOS':^15}"]
        for cls, entry in classes.items():
            gt = "" if cls == "mAP" else str(result.num_valid_gt[region][cls])
            lines.append(f"{cls:<11}{gt:>6}  {_cell(entry['3d'])}  {_cell(entry['bev'])}  {_cell(entry['aos'])}")
    lines += [f"note: {n}" for n in result.notes]
    return "\n".join(lines)


def format_astyx(result: ProtocolResult) -> str:
    classes = list(next(iter(result.metrics.values())).keys())
    lines: List[str] = [
        f"Astyx evaluation, {result.num_frames} frames, IoU 0.5. AP|R11 (AP|R40), percent.",
        f"{'level':<10}{'class':<6}{'GT':>6}  {'3D':^15}  {'BEV':^15}",
    ]
    for level, per_class in result.metrics.items():
        for cls in classes:
            entry = per_class[cls]
            lines.append(f"{level:<10}{cls:<6}{result.num_valid_gt[level][cls]:>6}  {_cell(entry['3d'])}  {_cell(entry['bev'])}")
    lines += [f"note: {n}" for n in result.notes]
    return "\n".join(lines)


def format_result(result: ProtocolResult) -> str:
    return format_vod(result) if result.protocol == "vod" else format_astyx(result)
