"""What the detection files of every dataset share: one file a frame, written crash-safe, and the folder's marker.

Each dataset's own format lives in its home (:mod:`mvfan.datasets.vod.detection_files`: KITTI
result files, camera frame; :mod:`mvfan.datasets.astyx.detection_files`: ground-truth-style JSON,
radar frame); docs/detection_files.md gives both formats field by field. Here: frame ids that are
safe file names, the folder of one ``<frame_id><suffix>`` a frame, the ``INCOMPLETE`` marker
while it is written, and the look-up of a folder's files for a reader.
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Dict, Iterable, Iterator, List, Optional, Sequence

import numpy as np

from mvfan.data.dataset import is_frame_id
from mvfan.errors import DataFormatError, MvfanError, PathLike
from mvfan.io import write_atomic, write_output
from mvfan.reliability import Interrupted
from mvfan.structures import Detections

__all__ = [
    "INCOMPLETE", "UNKNOWN", "check_complete", "detection_boxes64", "detection_frame_paths", "detection_scores64", "frame_file",
    "make_detection_folder", "write_detection_folder", "write_detection_text", "writing_detection_folder",
]

UNKNOWN = -1  # truncation / occlusion of a detection: KITTI and OpenPCDet result files write -1


def frame_file(out_dir: PathLike, frame_id: str, suffix: str, what: str = "detections") -> Path:
    """``<out_dir>/<frame_id><suffix>``, refusing a frame id that is not a plain file name.

    Frame ids come from split lists and other files a user may not have written: ``../x``, an
    absolute path, a separator or a newline must never let a writer leave ``out_dir``.
    """
    if not is_frame_id(frame_id):
        raise MvfanError(f"{what}: frame id {frame_id!r:.80} cannot be a file name (letters, digits, '_' or '-' only)")
    return Path(out_dir) / f"{frame_id}{suffix}"


def detection_boxes64(detections: Detections) -> np.ndarray:
    """(N, 7) float64 radar boxes of the detections."""
    return detections.boxes.tensor.detach().to("cpu").double().numpy().reshape(-1, 7)


def detection_scores64(detections: Detections) -> List[float]:
    """The detections' scores as Python floats (float64)."""
    return [float(s) for s in detections.scores.detach().to("cpu").double().tolist()]


def write_detection_text(path: Path, text: str) -> None:
    """Write one detection file, atomically (a failed write leaves no partial file)."""
    write_output(path, text, "detection file")


def make_detection_folder(out_dir: PathLike) -> Path:
    """Create a detection folder (and its parents); an existing folder is kept as it is."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise MvfanError(f"detection folder {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise MvfanError(f"cannot create detection folder {out}: {err.strerror or err}") from None
    return out


def write_detection_folder(out_dir: PathLike, detections: Iterable[Detections], suffix: str,
                           write_one: Callable[[Path, Detections], None], expected: Optional[int] = None) -> List[Path]:
    """``write_one(<out_dir>/<frame_id><suffix>, detections)`` for every frame, the folder marked while it is written.

    Returns the paths in input order; a frame given twice is an error. ``expected`` (the number of
    frames, when known) goes into the marker (:func:`writing_detection_folder`).
    """
    out = make_detection_folder(out_dir)
    paths: List[Path] = []
    seen = set()
    with writing_detection_folder(out, lambda: len(paths), expected):
        for det in detections:  # may be computed as they come (mvfan.engine.inference.iter_predictions)
            path = frame_file(out, det.frame_id, suffix)
            if det.frame_id in seen:
                raise MvfanError(f"detections: frame {det.frame_id!r} given twice; one file a frame")
            seen.add(det.frame_id)
            write_one(path, det)
            paths.append(path)
    return paths


# The file that marks a detection folder as being written, or left incomplete (a run interrupted,
# killed, or stopped by a failed write): `mvfan evaluate --pred-dir` refuses such a folder.
INCOMPLETE = "INCOMPLETE"


@contextmanager
def writing_detection_folder(out: Path, written: Callable[[], int], expected: Optional[int] = None) -> Iterator[None]:
    """Mark ``out`` incomplete (``out/INCOMPLETE``) while its detection files are written; unmark it when done.

    A run that is interrupted, fails or is killed leaves the marker, so that its folder, which holds
    only the frames written so far, cannot be scored as if it were complete.
    ``written()`` counts the files written so far, ``expected`` is the total (None: unknown).
    """
    marker = Path(out) / INCOMPLETE
    marked_before = marker.is_file()  # an earlier run's files may still be there, incomplete
    write_output(marker, f"mvfan is writing the detection files of this folder (process {os.getpid()}, started "
                 f"{time.strftime('%Y-%m-%d %H:%M:%S')}); they are complete once this file is gone\n", "the marker")
    try:
        yield
    except BaseException as err:
        if written() == 0 and not marked_before:  # nothing written: the folder is left as it was
            _remove_quietly(marker)
            raise
        of = f" of {expected}" if expected is not None else ""
        cause = f"interrupted by {err.name}" if isinstance(err, Interrupted) else "stopped by an error"
        try:  # best effort: on a full disk the first marker stays, which says as much
            write_atomic(marker, f"incomplete: {cause} after {written()}{of} detection files\n")
        except OSError:
            pass
        if isinstance(err, Interrupted):
            err.note(f"{out} holds the {written()}{of} detection files written so far and is marked incomplete "
                     f"({marker}), which `mvfan evaluate` refuses")
        raise
    try:
        marker.unlink()
    except OSError as err:
        raise MvfanError(f"cannot remove {marker} (the folder's files are complete): {err.strerror or err}") from None


def _remove_quietly(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError:
        pass


def check_complete(directory: PathLike) -> None:
    """Refuse a detection folder marked incomplete by :func:`writing_detection_folder` (MvfanError naming it)."""
    marker = Path(directory) / INCOMPLETE
    if marker.is_file():
        try:
            why = marker.read_text(encoding="utf-8", errors="replace").strip().splitlines()[0][:200]
        except (OSError, IndexError):
            why = "no reason recorded"
        raise MvfanError(f"{directory}: the detection files are incomplete ({marker}: {why}); scoring them would evaluate only "
                         "the frames written so far: write the folder again (`mvfan predict ... --overwrite`)")


def detection_frame_paths(directory: PathLike, frame_ids: Optional[Sequence[str]], suffix: str, what: str) -> Dict[str, Path]:
    folder = Path(directory)
    if not folder.is_dir():
        raise DataFormatError(folder, f"{what} folder not found" + (" (it is a file)" if folder.exists() else ""))
    if frame_ids is None:
        found = sorted(p for p in folder.glob(f"*{suffix}") if p.is_file())
        if not found:
            raise DataFormatError(folder, f"no {what} files (*{suffix}) in this folder; expected one <frame_id>{suffix} a frame")
        return {p.name[: -len(suffix)]: p for p in found}
    ids = [str(i) for i in frame_ids]
    unsafe = [i for i in ids if not is_frame_id(i)]
    if unsafe:
        raise DataFormatError(folder, f"listed frame id {unsafe[0][:60]!r} cannot be a file name in this folder "
                              "(letters, digits, '_' or '-' only)")
    paths = {i: folder / f"{i}{suffix}" for i in ids}
    missing = [i for i, p in paths.items() if not p.is_file()]
    if missing:
        raise DataFormatError(folder, f"{len(missing)} of {len(paths)} listed frames have no {what} file (first: "
                              f"{missing[0]}{suffix}); a frame without detections still needs an (empty) file")
    return paths
