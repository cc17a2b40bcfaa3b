"""What the package asks of a dataset: the frozen entry each dataset's home fills in.

The table of entries is :data:`mvfan.datasets.DATASETS`; training, inference, evaluation, the
simulator's helpers and the command line look a dataset up there instead of branching on its
name. A dataset's home (``mvfan/datasets/<name>/``) subclasses :class:`DatasetEntry` with its
loader, detection files, ground truth and protocols (docs/layout.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

from mvfan.config.dataset_names import PROTOCOLS, TITLES
from mvfan.config.schema import DataConfig
from mvfan.data.dataset import RadarDataset, Transform
from mvfan.errors import PathLike
from mvfan.eval.boxes import EvalBoxes
from mvfan.eval.protocol import ProtocolResult
from mvfan.structures import Detections

__all__ = ["DatasetEntry"]


@dataclass(frozen=True)
class DatasetEntry:
    """One dataset as the rest of the package sees it; each home subclasses it and fills in the methods.

    Attributes:
        name: the key of :data:`mvfan.datasets.DATASETS`, ``data.dataset`` of a config and
            ``--dataset`` of the command line (a key of :data:`mvfan.config.dataset_names.PROTOCOLS`).
        headline_metric: the figure the dataset's papers lead with, a dotted path into the
            evaluation JSON; training keeps the checkpoint that maximises it.
        detection_suffix: the suffix of its detection files, one ``<frame_id><suffix>`` a frame.

    Detection *records* are the objects a detection file holds, as its reader returns them (VoD:
    KITTI camera-frame objects; Astyx: scored Astyx objects); in-memory detections are scored
    through exactly those records, so their figures equal those of the written files.
    """

    name: str
    headline_metric: str
    detection_suffix: str

    @property
    def title(self) -> str:
        """How messages and tables name the dataset (``VoD``)."""
        return TITLES[self.name]

    @property
    def protocols(self) -> Tuple[str, ...]:
        """Its evaluation protocols, the default first (docs/evaluation.md)."""
        return PROTOCOLS[self.name]

    # ----------------------------------------------------------------- loading

    def open(self, root: PathLike, split: str, num_scans: int = 1) -> RadarDataset:
        """The raw loader of a split (all point columns, no filter, no transforms; `mvfan inspect`, evaluation)."""
        raise NotImplementedError

    def from_config(self, data: DataConfig, root: PathLike, split: str, transforms: Optional[Transform],
                    seed: int) -> RadarDataset:
        """The loader of a split with the config's classes, point features and filters, and ``transforms``."""
        raise NotImplementedError

    # ----------------------------------------------------------------- detection files

    def read_detections(self, directory: PathLike) -> Dict[str, list]:
        """``{frame_id: records}`` of a folder of detection files (every file needs its scores)."""
        raise NotImplementedError

    def detection_records(self, ds: RadarDataset, detections: Detections) -> list:
        """The records a reader gets back from the file this frame's ``detections`` would be written to."""
        raise NotImplementedError

    def write_detection_file(self, ds: RadarDataset, path: PathLike, detections: Detections) -> None:
        """Write one frame's detection file, atomically."""
        raise NotImplementedError

    def write_detections(self, ds: RadarDataset, detections: Iterable[Detections], out_dir: PathLike) -> List[Path]:
        """One detection file per frame of ``ds`` (``out_dir/INCOMPLETE`` marks the folder meanwhile)."""
        raise NotImplementedError

    # ----------------------------------------------------------------- evaluation

    def ground_truth(self, ds: RadarDataset, frame_ids: Sequence[str], protocol: str) -> Dict[str, EvalBoxes]:
        """Ground truth of ``frame_ids`` as ``protocol`` sees it."""
        raise NotImplementedError

    def score(self, ds: RadarDataset, records: Dict[str, list], protocol: str) -> ProtocolResult:
        """Score detection records of frames of ``ds`` with ``protocol`` (one of :attr:`protocols`)."""
        raise NotImplementedError
