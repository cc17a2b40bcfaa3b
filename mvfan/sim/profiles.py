"""Per-dataset constants: the radar, the ego-motion prior, the scene generator and the output hooks.

Values were calibrated so that the simulated statistics match the real ones of DATASETS.md
(docs/simulator.md lists the measured numbers next to the real ones).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from mvfan.datasets.astyx.loader import ASTYX_FEATURES
from mvfan.datasets.vod.loader import VOD_FEATURES
from mvfan.sim import astyx_format, vod_format
from mvfan.sim.scenes import ASTYX_ACTORS, VOD_ACTORS, astyx_scene, vod_scene
from mvfan.sim.sensor import SensorModel
from mvfan.sim.world import World

SCAN_PERIOD_S = 1.0 / 13.0  # VoD radar scan rate (13 Hz)


@dataclass(frozen=True)
class EgoPrior:
    """How the ego vehicle moves: standing with ``stand_prob``, creeping (queues, junctions) at
    a speed uniform in ``slow_range`` with ``slow_prob``, else a forward speed from a normal
    distribution clipped to ``speed_range``; always with a small yaw rate."""

    stand_prob: float
    slow_prob: float
    slow_range: Tuple[float, float]
    speed_mean_ms: float
    speed_std_ms: float
    speed_range: Tuple[float, float]
    yaw_rate_std: float  # rad/s


@dataclass(frozen=True)
class Profile:
    fmt: str
    sensor: SensorModel
    ego: EgoPrior
    scene: Callable[[np.random.Generator], World]
    max_scans: int
    feature_names: Tuple[str, ...]
    columns: Callable  # (Detections, time_index) -> (N, C)
    in_view: Callable[[np.ndarray], np.ndarray]  # annotated area, radar-frame boxes -> (M,) bool
    frame_id: Callable[[int], str]
    annotator_offset_m: Tuple[float, float, float]  # camera/lidar position in the radar frame
    hidden_share: float  # objects occluded more than this from the annotator's view get no label
    actors: Dict[str, Tuple[str, Tuple]]  # class -> (surface, size prior) of the scene's road users
    # the files: folders first, then each frame (out, SimFrame, index), then a manifest (out, frame ids) if the release has one
    make_folders: Callable[[Path], None]
    write_frame: Callable[[Path, object, int], None]
    write_manifest: Optional[Callable[[Path, List[str]], None]]
    # boxes (M, 7), class names -> the boxes a loader reads back from the written labels
    written_boxes: Callable[[np.ndarray, Sequence[str]], np.ndarray]
    # radar-frame points (N, 3) -> (N,) inside the detection view beyond the range (VoD: the camera image); None: no such view
    camera_view: Optional[Callable[[np.ndarray], np.ndarray]]
    moving_column: str  # the Doppler column that tells moving points (|v| > 0.5 m/s) in the summary
    moving_definition: str
    report_range_bins: Tuple[float, ...]  # object-range bins (m) of the report's hit shares


VOD_SENSOR = SensorModel(
    height_m=0.7, ground_up=(0.0, 0.0, 1.0), lever_arm_m=3.6, range_m=(1.0, 64.0),
    azimuth_fov_deg=60.0, elevation_fov_deg=15.0, budget_db=88.0, pattern_loss_db=(4.0, 4.0),
    density_scale=4.1, range_exponent=0.6, max_candidates=150,
    sigma_range_m=0.05, sigma_azimuth_deg=0.4, sigma_elevation_deg=0.3, sigma_doppler_ms=0.05, sigma_rcs_db=3.0,
    cell=(0.2, 1.5, 0.1), ego_error=(0.01, 0.03), ground_rate=40.0, ground_range_m=30.0,
    noise_rate=3.0, noise_doppler_ms=15.0, multipath_prob=0.08, multipath_loss_db=(4.0, 12.0),
    ground_bounce_prob=0.05, ground_bounce_loss_db=(3.0, 10.0), sidelobe_db=58.0, sidelobe_offset_deg=(8.0, 25.0),
)

# Road plane fitted to the bottoms of the 2371 annotated objects of the release:
# z = -1.593 + 0.048 x - 0.073 y (radar frame), i.e. ~2.7 deg pitch and ~4.2 deg roll.
_ASTYX_UP = np.array([-0.048, 0.073, 1.0])
ASTYX_SENSOR = SensorModel(
    height_m=float(1.593 / np.linalg.norm(_ASTYX_UP)), ground_up=tuple(_ASTYX_UP / np.linalg.norm(_ASTYX_UP)),
    lever_arm_m=3.6, range_m=(1.0, 100.0), azimuth_fov_deg=60.0, elevation_fov_deg=18.0, budget_db=96.0,
    pattern_loss_db=(4.0, 60.0), density_scale=30.0, range_exponent=0.5, max_candidates=1500,
    sigma_range_m=0.04, sigma_azimuth_deg=0.5, sigma_elevation_deg=0.4, sigma_doppler_ms=0.04, sigma_rcs_db=1.0,
    cell=(0.15, 1.0, 0.0812), ego_error=(0.01, 0.03), ground_rate=150.0, ground_range_m=50.0,
    noise_rate=20.0, noise_doppler_ms=5.2, multipath_prob=0.1, multipath_loss_db=(4.0, 12.0),
    ground_bounce_prob=0.15, ground_bounce_loss_db=(3.0, 10.0), sidelobe_db=55.0, sidelobe_offset_deg=(6.0, 25.0),
)

@functools.lru_cache(maxsize=None)
def _astyx_calibration() -> str:
    return astyx_format.calibration_json(ASTYX_SENSOR.ground_up)  # the same for every frame


def _write_astyx_frame(root: Path, frame, index: int) -> None:
    astyx_format.write_astyx_frame(root, frame, index, _astyx_calibration())


def _as_written(boxes: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """Astyx labels keep the boxes as simulated (full-precision JSON)."""
    return boxes


PROFILES = {
    "vod": Profile(
        fmt="vod", sensor=VOD_SENSOR, scene=vod_scene,
        ego=EgoPrior(stand_prob=0.27, slow_prob=0.05, slow_range=(0.2, 2.0), speed_mean_ms=7.0, speed_std_ms=3.0,
                     speed_range=(2.0, 15.0), yaw_rate_std=0.08),
        max_scans=5, feature_names=VOD_FEATURES, columns=vod_format.vod_columns, in_view=vod_format.vod_in_view,
        frame_id=vod_format.vod_frame_id, annotator_offset_m=(-1.54, 0.09, 0.82),  # the camera (VoD calib)
        hidden_share=0.95, actors=VOD_ACTORS,
        make_folders=vod_format.make_vod_folders, write_frame=vod_format.write_vod_frame, write_manifest=None,
        written_boxes=vod_format.vod_written_boxes, camera_view=vod_format.vod_camera_view,
        moving_column="v_r_comp", moving_definition="|v_r_comp| > 0.5 m/s, ego-motion compensated",
        report_range_bins=(0, 10, 20, 30, 40, 50),
    ),
    "astyx": Profile(
        fmt="astyx", sensor=ASTYX_SENSOR, scene=astyx_scene,
        # the release: ~15% of frames with most |V_r| <= 0.5 m/s, one frame with all V_r = 0
        ego=EgoPrior(stand_prob=0.03, slow_prob=0.1, slow_range=(0.05, 0.5), speed_mean_ms=10.0, speed_std_ms=4.0,
                     speed_range=(2.0, 20.0), yaw_rate_std=0.06),
        max_scans=1, feature_names=ASTYX_FEATURES, columns=astyx_format.astyx_columns,
        in_view=astyx_format.astyx_in_view, frame_id=astyx_format.astyx_frame_id,
        annotator_offset_m=(-0.12, 0.02, 0.13),  # the lidar of calibration_json
        hidden_share=0.999,  # Astyx labels even nearly hidden cars (lidar sees through gaps)
        actors=ASTYX_ACTORS,
        make_folders=astyx_format.make_astyx_folders, write_frame=_write_astyx_frame,
        write_manifest=astyx_format.write_astyx_manifest, written_boxes=_as_written, camera_view=None,
        moving_column="v_r", moving_definition="|V_r| > 0.5 m/s; Astyx V_r is relative to the moving ego vehicle, not compensated",
        report_range_bins=(0, 20, 40, 60, 80, 120),
    ),
}
