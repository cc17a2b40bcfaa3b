"""Property tests of every reader: a corrupted file loads correctly or raises the project's own error.

Valid files come from the simulator (and, where present, the real Astyx release); hypothesis
corrupts them (truncation, bit flips, wrong field counts, non-numeric / NaN / inf / huge tokens,
empty files, other encodings, invalid UTF-8, binary garbage, structural JSON / YAML edits). The
property: the reader returns a well-formed result, or raises a DataFormatError (ConfigError for
configs) whose message names the file and, for a readable text file, the line, field or object.
Any other exception type (ValueError, UnicodeDecodeError, OverflowError, LinAlgError, ...) fails.
Each test also checks that both outcomes occurred, so a strategy that only ever breaks (or never
breaks) the file fails too. tests/test_corruption.py is the short seeded version over whole datasets.
"""

from __future__ import annotations

import copy
import json
import math
import re
import struct
from collections import Counter
from pathlib import Path
from typing import Any, Callable, List, Sequence

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from conftest import ASTYX_ROOT
from mvfan.config import Config, commented_config, dump_config, load_config
from mvfan.data.kitti_format import parse_vod_calib
from mvfan.datasets.astyx.detection_files import read_astyx_dir
from mvfan.datasets.astyx.loader import AstyxDataset, read_astyx_calibration
from mvfan.datasets.vod.detection_files import read_kitti_dir
from mvfan.datasets.vod.loader import VodDataset
from mvfan.errors import ConfigError, DataFormatError
from mvfan.sim import write_dataset
from mvfan.sim.detections import write_perturbed_detections
from mvfan.structures import Frame

# Deterministic and database-less, so CI sees the same examples on every run.
FUZZ = settings(max_examples=120, deadline=None, derandomize=True, database=None, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

BAD_TOKENS = [
    "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e999", "-1e999", "3.5e38", "-3.5e38", "1e308", "1e-320", "-0",
    "abc", "x", "1,5", "0x1A", "--1", ".", "e5", "1" + "0" * 400, "\x00", "é", "١٢", "True", "null", "[]", "{", '"',
]
INVALID_UTF8 = [b"\xff", b"\xfe\xff", b"\xc3\x28", b"\xed\xa0\x80", b"\xf4\x90\x80\x80", b"\x80", b"\xe2\x82"]
FLOAT32_SPECIALS = [math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, -0.0, 1e30]
_TOKEN = re.compile(rb"[^\s]+")


# --------------------------------------------------------------------------- strategies


@st.composite
def byte_corruption(draw, originals: List[bytes], binary_floats: bool = False) -> bytes:
    """1-3 byte- or token-level corruptions of one of ``originals``."""
    data = draw(st.sampled_from(originals))
    kinds = ["truncate", "flip", "insert", "delete", "token", "drop_token", "dup_token", "line", "empty", "garbage",
             "encoding", "invalid_utf8", "crlf", "whitespace"]
    if binary_floats:
        kinds += ["float32", "float32", "append"]
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(kinds))
        n = len(data)
        at = draw(st.integers(0, n)) if n else 0
        if kind == "truncate":
            data = data[:at]
        elif kind == "flip" and n:
            b = bytearray(data)
            for _ in range(draw(st.integers(1, 4))):
                b[draw(st.integers(0, n - 1))] ^= 1 << draw(st.integers(0, 7))
            data = bytes(b)
        elif kind == "insert":
            data = data[:at] + draw(st.binary(min_size=1, max_size=8)) + data[at:]
        elif kind == "delete":
            data = data[:at] + data[at + draw(st.integers(1, 64)):]
        elif kind in ("token", "drop_token", "dup_token"):
            tokens = list(_TOKEN.finditer(data))
            if tokens:
                m = tokens[draw(st.integers(0, len(tokens) - 1))]
                new = {"token": draw(st.sampled_from(BAD_TOKENS) | st.text(max_size=6)).encode("utf-8"),
                       "drop_token": b"", "dup_token": m.group() + b" " + m.group()}[kind]
                data = data[: m.start()] + new + data[m.end():]
        elif kind == "line":
            lines = data.split(b"\n")
            i = draw(st.integers(0, len(lines) - 1))
            lines[i:i + 1] = draw(st.sampled_from([[], [lines[i], lines[i]], [lines[i] + b" " + lines[i]]]))
            data = b"\n".join(lines)
        elif kind == "empty":
            data = b""
        elif kind == "garbage":
            data = draw(st.binary(max_size=300))
        elif kind == "encoding":
            data = (data.decode("utf-8", "replace") + draw(st.sampled_from(["", "é", "µ"]))).encode(
                draw(st.sampled_from(["utf-16", "utf-32", "cp1252", "latin-1"])), "replace")
        elif kind == "invalid_utf8":
            data = data[:at] + draw(st.sampled_from(INVALID_UTF8)) + data[at:]
        elif kind == "crlf":
            data = data.replace(b"\n", b"\r\n")
        elif kind == "whitespace" and b" " in data:
            data = data.replace(b" ", draw(st.sampled_from([b"\t", b"  ", b"\x0b", "\u00a0".encode(), b""])), draw(st.integers(1, 5)))
        elif kind == "float32" and n >= 4:
            slot = draw(st.integers(0, n // 4 - 1)) * 4
            data = data[:slot] + struct.pack("<f", draw(st.sampled_from(FLOAT32_SPECIALS))) + data[slot + 4:]
        elif kind == "append":
            data = data + draw(st.binary(min_size=28, max_size=28))
    return data


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-5, 5) | st.sampled_from([10**400, -(10**400), 2**64, -1, 3])
    | st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([1e308, -1e308, 3.5e38, 0.0, 1e-320])
    | st.text(max_size=8) | st.sampled_from(["Car", "camera_front", "Towed Object", "1.0"]),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)


def _slots(node: Any, out: list) -> list:
    """Every (container, key) of a parsed JSON / YAML document, depth first."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, value in list(items):
        out.append((node, key))
        _slots(value, out)
    return out


@st.composite
def structural_edit(draw, docs: List[Any], values=JSON_VALUES) -> Any:
    """A parsed document with 1-3 values replaced, deleted, duplicated, or wrapped in a list."""
    doc = copy.deepcopy(draw(st.sampled_from(docs)))
    for _ in range(draw(st.integers(1, 3))):
        slots = _slots(doc, [])
        if not slots:
            break
        node, key = draw(st.sampled_from(slots))
        action = draw(st.sampled_from(["replace", "replace", "delete", "wrap", "append"]))
        if action == "replace":
            node[key] = draw(values)
        elif action == "delete":
            del node[key]
        elif action == "wrap":
            node[key] = [node[key]]
        elif isinstance(node, list):
            node.append(copy.deepcopy(node[key]))
        else:
            node[draw(st.text(max_size=6))] = draw(values)
    return doc


def json_corruption(originals: List[bytes]):
    docs = [json.loads(o) for o in originals]
    edited = structural_edit(docs).map(lambda d: json.dumps(d, allow_nan=True).encode("utf-8"))
    return edited | byte_corruption(originals)


# --------------------------------------------------------------------------- the property


_PLACE = re.compile(r"\b(?:point|object)s? \d+|objects\[\d+\]")


def run_fuzz(path: Path, strategy, load: Callable[[], Any], check_loaded: Callable[[Any], None],
             names_place: bool = True, examples: Sequence[bytes] = ()) -> Counter:
    """Write each example to ``path``, call ``load()``; restore the file afterwards. Returns the outcomes.

    ``examples`` are always tried as well: the corruptions that once let another exception escape.
    """
    original = path.read_bytes()
    outcomes: Counter = Counter()

    def property_holds(data: bytes) -> None:
        path.write_bytes(data)
        try:
            result = load()
        except DataFormatError as err:
            outcomes["refused"] += 1
            assert err.path == str(path) and str(err).startswith(str(path)), f"message does not name {path}: {err}"
            if names_place and _is_utf8(data) and data.strip():
                assert err.line is not None or err.field is not None or _PLACE.search(err.detail), f"no line/field: {err}"
            return
        outcomes["loaded"] += 1
        check_loaded(result)

    for data in examples:
        property_holds = example(data=data)(property_holds)
    try:
        FUZZ(given(data=strategy)(property_holds))()
    finally:
        path.write_bytes(original)
    assert outcomes["refused"] > 0 and outcomes["loaded"] > 0, outcomes
    return outcomes


def _is_utf8(data: bytes) -> bool:
    try:
        data.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def check_frame(frame: Frame) -> None:
    assert isinstance(frame, Frame)
    assert frame.points.dtype.is_floating_point and bool(frame.points.isfinite().all())
    assert bool(frame.boxes.tensor.isfinite().all()) and bool((frame.boxes.tensor[:, 3:6] > 0).all())


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def vod(tmp_path_factory) -> VodDataset:
    root = tmp_path_factory.mktemp("fuzz") / "vod"
    write_dataset("vod", root, 2, seed=5, progress=False, val_fraction=0.0)
    return VodDataset(root, "train")


@pytest.fixture(scope="module")
def astyx(tmp_path_factory) -> AstyxDataset:
    root = tmp_path_factory.mktemp("fuzz") / "astyx"
    write_dataset("astyx", root, 2, seed=5, progress=False, val_fraction=0.0)
    return AstyxDataset(root, "train")


def astyx_originals(ds: AstyxDataset, kind: str) -> List[bytes]:
    """The simulated file of the first frame and, where the real release is present, its frame 000000."""
    folder, suffix = {"points": ("radar_6455", ".txt"), "labels": ("groundtruth_obj3d", ".json"), "calib": ("calibration", ".json")}[kind]
    originals = [ds.path(kind, ds.frame_ids[0]).read_bytes()]
    real = ASTYX_ROOT / folder / f"000000{suffix}"
    if real.is_file():
        originals.append(real.read_bytes())
    return originals


# --------------------------------------------------------------------------- VoD


def test_vod_point_file(vod):
    frame_id = vod.frame_ids[0]
    path = vod.paths(frame_id)[0]
    run_fuzz(path, byte_corruption([path.read_bytes()], binary_floats=True), lambda: vod.load_frame(frame_id), check_frame,
             names_place=False)  # a size that is not a multiple of 28 concerns the whole file


def test_vod_label_file(vod):
    frame_id = vod.frame_ids[0]
    path = vod.paths(frame_id)[2]
    original = path.read_bytes()
    fields = original.split(b"\n")[0].split(b" ")
    fields[8] = b"1e-320"  # h: positive in float64, 0 in float32 (Boxes3D's ValueError escaped)
    tiny = b" ".join(fields) + b"\n" + original
    run_fuzz(path, byte_corruption([original]), lambda: vod.load_frame(frame_id), check_frame, examples=[tiny])


def _check_vod_calib(calib) -> None:
    for m in (calib.P2, calib.R0_rect, calib.Tr_velo_to_cam, calib.camera_to_radar_4x4):
        assert np.isfinite(m).all()
    assert calib.P2.shape == (3, 4) and calib.R0_rect.shape == (3, 3) and calib.Tr_velo_to_cam.shape == (3, 4)


def _with_line(text: bytes, key: bytes, values: str) -> bytes:
    return b"\n".join(key + b": " + values.encode() if line.startswith(key + b":") else line for line in text.split(b"\n"))


def test_vod_calibration_file(vod):
    path = vod.paths(vod.frame_ids[0])[1]
    original = path.read_bytes()
    # det 8e-6 passes a determinant check, but the inverse translation (-50 * 1e308) is infinite
    not_invertible = _with_line(original, b"Tr_velo_to_cam", "0.02 0 0 1e308 0 0.02 0 0 0 0 0.02 0")
    run_fuzz(path, byte_corruption([original]), lambda: parse_vod_calib(path), _check_vod_calib, examples=[not_invertible])


# --------------------------------------------------------------------------- Astyx


def test_astyx_radar_file(astyx):
    frame_id = astyx.frame_ids[0]
    run_fuzz(astyx.path("points", frame_id), byte_corruption(astyx_originals(astyx, "points")),
             lambda: astyx.load_frame(frame_id), check_frame)


def _edit(original: bytes, edit: Callable[[Any], None]) -> bytes:
    doc = json.loads(original)
    edit(doc)
    return json.dumps(doc).encode("utf-8")


def test_astyx_ground_truth_json(astyx):
    frame_id = astyx.frame_ids[0]
    originals = astyx_originals(astyx, "labels")
    huge = _edit(originals[0], lambda d: d["objects"][0]["center3d"].__setitem__(0, 10**400))  # OverflowError
    tiny = _edit(originals[0], lambda d: d["objects"][0]["dimension3d"].__setitem__(2, 1e-320))  # 0 in float32: ValueError
    too_many_digits = originals[0].replace(b'"frame_index": 0', b'"frame_index": ' + b"7" * 5000)  # ValueError
    run_fuzz(astyx.path("labels", frame_id), json_corruption(originals), lambda: astyx.load_frame(frame_id), check_frame,
             examples=[huge, tiny, too_many_digits, b"[" * 100_000])  # the last: RecursionError


def _check_astyx_calib(calib) -> None:
    assert calib.camera_to_radar.shape == (4, 4) and calib.camera_K.shape == (3, 3)
    assert np.isfinite(calib.radar_to_camera).all() and np.isfinite(calib.camera_K).all()
    calib.project_radar(np.array([[10.0, 0.0, 0.0]]))  # must not raise


def test_astyx_calibration_json(astyx):
    path = astyx.path("calib", astyx.frame_ids[0])
    originals = astyx_originals(astyx, "calib")

    def camera(edit):
        return _edit(originals[0], lambda d: edit(next(s for s in d["sensors"] if s["sensor_uid"] == "camera_front")))

    examples = [
        _edit(originals[0], lambda d: d["sensors"][0].__setitem__("sensor_uid", ["radar_6455"])),  # TypeError: unhashable
        camera(lambda s: s["calib_data"].__setitem__("T_to_ref_COS", [[0.0] * 4] * 4)),  # LinAlgError on projection
        camera(lambda s: s["calib_data"]["K"][0].__setitem__(0, 10**400)),  # OverflowError
    ]
    run_fuzz(path, json_corruption(originals), lambda: read_astyx_calibration(path), _check_astyx_calib, examples=examples)


# --------------------------------------------------------------------------- detection files


def _check_records(records) -> None:
    for objects in records.values():
        for obj in objects:
            assert obj.score is not None and math.isfinite(obj.score)


@pytest.mark.parametrize("fmt", ["vod", "astyx"])
def test_detection_files(fmt, vod, astyx, tmp_path):
    ds = vod if fmt == "vod" else astyx
    out = tmp_path / "det"
    write_perturbed_detections(fmt, ds.root, "train", out, seed=3, false_positives_per_frame=2.0, progress=False)
    frame_id = ds.frame_ids[0]
    suffix = ".txt" if fmt == "vod" else ".json"
    path = out / f"{frame_id}{suffix}"
    originals = [path.read_bytes()]
    assert originals[0].strip(), "the simulated detections should not be empty"
    if fmt == "vod":
        run_fuzz(path, byte_corruption(originals), lambda: read_kitti_dir(out, [frame_id]), _check_records)
    else:
        huge_score = _edit(originals[0], lambda d: d["objects"][0].__setitem__("score", 10**400))  # OverflowError
        run_fuzz(path, json_corruption(originals), lambda: read_astyx_dir(out, [frame_id]), _check_records, examples=[huge_score])


# --------------------------------------------------------------------------- YAML configs


YAML_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 3) | st.sampled_from([10**400, 2**64, 0])
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8)
    | st.sampled_from(["pi", "pi/0", "2*pi/3", "1e-3", "1e999", "vod", "astyx", "bf16"]),
    lambda inner: st.lists(inner, max_size=7) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=10,
)
_YAML_TAGS = ["!!python/object/apply:os.getcwd []", "!foo", "!<tag:x>", "!!binary", "!!set", "!!str", "!!timestamp",
              "!!bool", "!!int", "!!float", "!!null", "!!omap", "!!seq", "!!map"]


@st.composite
def yaml_corruption(draw, text: str) -> bytes:
    choice = draw(st.sampled_from(["edit", "bytes", "tag"]))
    if choice == "edit":
        doc = draw(structural_edit([yaml.safe_load(text)], YAML_VALUES))
        return yaml.safe_dump(doc, sort_keys=False).encode("utf-8")
    if choice == "bytes":
        return draw(byte_corruption([text.encode("utf-8")]))
    lines = text.split("\n")
    values = [i for i, line in enumerate(lines) if re.match(r"^\s*[a-z_]+: \S", line)]
    i = draw(st.sampled_from(values))
    key, _, value = lines[i].partition(": ")
    lines[i] = f"{key}: {draw(st.sampled_from(_YAML_TAGS))} {value}"
    return "\n".join(lines).encode("utf-8")


_DERIVED = Path(__file__).resolve().parents[1] / "benchmarks" / "astyx_configs" / "astyx_pp_fa_2ep.yaml"


@pytest.mark.parametrize("name", ["vod_mvfan", "astyx_pointpillars", "derived"])
def test_yaml_config(name, tmp_path):
    # Whole files as `mvfan config` prints them (flat, commented), and a file with a base: (a built-in by name).
    text = _DERIVED.read_text(encoding="utf-8") if name == "derived" else commented_config(name)
    path = tmp_path / "fuzzed.yaml"
    outcomes: Counter = Counter()
    examples = [  # each once let another exception type escape
        b"\xff" + text.encode("utf-8"),  # UnicodeDecodeError
        re.sub(r"lr: \S+", "lr: 1" + "0" * 400, text).encode(),  # OverflowError: an int too big for a float field
        re.sub(r"seed: \S+", "seed: " + "7" * 5000, text).encode(),  # ValueError: beyond the 4300-digit limit
        re.sub(r"precision: \S+", "precision: !!timestamp fp32", text).encode(),  # AttributeError inside PyYAML
        re.sub(r"shuffle_points: \S+", "shuffle_points: !!bool maybe", text).encode(),  # KeyError inside PyYAML
        re.sub(r"epochs: \S+", 'epochs: !!int ""', text).encode(),  # IndexError inside PyYAML
        re.sub(r"point_range_m: .*", "point_range_m: [-1.0e+308, -1.0e+308, -3.0, 1.0e+308, 1.0e+308, 2.0]", text).encode(),
        ("data: " + "[" * 5000 + "\n").encode(),  # RecursionError
        re.sub(r"base: \S+", "base: " + "x/" * 3000 + ".yaml", text).encode(),  # OSError: file name too long
        re.sub(r"base: \S+", lambda m: 'base: "a\\0.yaml"', text).encode(),  # ValueError: embedded null byte
    ]
    examples = [data for data in examples if data != text.encode()]  # what applies to this text

    def property_holds(data: bytes) -> None:
        path.write_bytes(data)
        try:
            cfg = load_config(path)
        except ConfigError as err:
            outcomes["refused"] += 1
            assert str(path) in str(err), f"message does not name {path}: {err}"
            return
        outcomes["loaded"] += 1
        assert isinstance(cfg, Config)
        again = path.with_name("again.yaml")
        again.write_text(dump_config(cfg), encoding="utf-8")
        assert load_config(again) == cfg  # what loaded is a valid config, written back exactly

    for data in examples:
        property_holds = example(data=data)(property_holds)
    FUZZ(given(data=yaml_corruption(text))(property_holds))()
    assert outcomes["refused"] > 0 and outcomes["loaded"] > 0, outcomes
