"""Random corruptions of every file a loader reads: each loads or raises DataFormatError, nothing else.

A seeded, short version of the property tests that the reliability work extends.
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from mvfan.datasets.astyx.loader import AstyxDataset
from mvfan.datasets.vod.loader import VodDataset
from mvfan.errors import DataFormatError
from mvfan.sim import write_dataset

CORRUPTIONS = (
    lambda rng, d: d[: rng.randrange(len(d))] if d else d,  # truncation
    lambda rng, d: _flip_bit(rng, d),
    lambda rng, d: b"",
    lambda rng, d: d.replace(b" ", b" x ", 1),  # a non-numeric token / wrong field count
    lambda rng, d: d.replace(b"1", b"nan", 1),
    lambda rng, d: d.replace(b"0", b"1e999", 1),
    lambda rng, d: d.replace(b"0", b"3e38", 1),  # finite, but overflows float32 in arithmetic
    lambda rng, d: d.decode("utf-8", "replace").encode("utf-16"),  # wrong encoding
    lambda rng, d: d.replace(b"\n", b"\n\n", 3),
)


def _flip_bit(rng: random.Random, data: bytes) -> bytes:
    if not data:
        return data
    b = bytearray(data)
    b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    return bytes(b)


def _load_all(fmt: str, root: Path) -> None:
    ds = VodDataset(root, "train") if fmt == "vod" else AstyxDataset(root, "train")
    for i, frame_id in enumerate(ds.frame_ids):
        ds[i]
        ds.load_calib(frame_id)


@pytest.mark.parametrize("fmt", ["vod", "astyx"])
def test_corrupted_files_raise_only_data_format_errors(tmp_path, fmt):
    root = tmp_path / fmt
    write_dataset(fmt, root, 2, progress=False, val_fraction=0.0)
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.name not in ("simulation.json", "dataset.json"))
    rng = random.Random(1234)
    outcomes = {"loaded": 0, "refused": 0}
    for _ in range(150):
        path = rng.choice(files)
        original = path.read_bytes()
        path.write_bytes(rng.choice(CORRUPTIONS)(rng, original))
        try:
            _load_all(fmt, root)
            outcomes["loaded"] += 1
        except DataFormatError as err:
            assert str(err).startswith(str(root)), err  # the message names the file
            outcomes["refused"] += 1
        finally:
            path.write_bytes(original)
    assert outcomes["refused"] > 50 and outcomes["loaded"] > 0, outcomes
