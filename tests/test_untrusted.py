"""Files mvfan did not write: configs with YAML tags, checkpoints, and frame ids that look like paths.

* A config is read with safe YAML only: a python tag (or any tag PyYAML's safe loader does not
  know) is a ConfigError naming the file, and the code in it never runs.
* A checkpoint is read with ``torch.load(weights_only=True)`` (tests/test_engine.py tries pickled
  code); its stored config is validated like a YAML file.
* Frame ids become file names. Split lists refuse ids that are not plain names (DataFormatError
  naming the split file and line), and every writer (detection files, figures) refuses them again,
  so nothing is ever written outside the output folder.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import List

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import write_split
from mvfan.config import CONFIG_DIR, commented_config, config_to_dict, load_config
from mvfan.datasets.astyx.detection_files import write_astyx_detections
from mvfan.datasets.astyx.loader import AstyxDataset
from mvfan.datasets.vod.detection_files import read_kitti_dir, write_vod_detections
from mvfan.datasets.vod.loader import VOD_DETECTION_CLASSES, VOD_REFERENCE_CALIB, VodDataset
from mvfan.engine import checkpoint as ckpt
from mvfan.engine.inference import write_detection_files
from mvfan.errors import ConfigError, DataFormatError, MvfanError
from mvfan.eval.detection_files import INCOMPLETE
from mvfan.sim import write_dataset
from mvfan.structures import Detections
from mvfan.viz.figures import render_figures

FUZZ = settings(max_examples=80, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
PLAIN_ID = re.compile(r"[A-Za-z0-9_\-]+")
UNSAFE_IDS = ["../x", "../../etc/passwd", "/tmp/mvfan-absolute", "a/b", "a\\b", "..", ".", "", "x\n", "x\x00y", "~", "C:x",
              " x", "x.y", "00001/../../x", "…", "ｘ"]
# Frame-id-like text: mostly the characters of paths, so that hypothesis tries traversals often.
ID_TEXT = st.text(alphabet=st.sampled_from(list("ab01_-./\\~: \n\t\x00") + ["é", "\u2028"]), min_size=0, max_size=12)


def files_under(folder: Path) -> List[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() or p.is_symlink())


# --------------------------------------------------------------------------- YAML configs


_PYTHON_TAGS = [
    "!!python/object/apply:os.system ['touch {marker}']",
    "!!python/object/new:os.system ['touch {marker}']",
    "!!python/object/apply:subprocess.check_call [['touch', '{marker}']]",
    "!<tag:yaml.org,2002:python/object/apply:os.system> ['touch {marker}']",
    "!!python/name:os.system",
    "!!python/module:os",
    "!!python/object:mvfan.config.Config {{}}",
]
_PLACES = {
    "section value": ("root: \"\"", "root: {tag}"),
    "list item": ("classes: [", "classes: [{tag}, "),
    "top level": ("\ndata:\n", "\nevil: {tag}\ndata:\n"),
    "whole section": ("\naugment:\n", "\naugment: {tag}\nunused:\n"),
}


@pytest.mark.parametrize("place", sorted(_PLACES))
@pytest.mark.parametrize("tag", _PYTHON_TAGS)
def test_python_tags_are_refused_and_never_run(tmp_path, tag, place):
    marker = tmp_path / "MARKER"
    text = (CONFIG_DIR / "vod.yaml").read_text(encoding="utf-8")
    old, new = _PLACES[place]
    assert old in text
    path = tmp_path / "evil.yaml"
    path.write_text(text.replace(old, new.format(tag=tag.format(marker=marker)), 1), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value) and "python/" in str(info.value)
    assert not marker.exists()


def test_python_tag_in_a_set_override_is_refused(tmp_path):
    marker = tmp_path / "MARKER"
    with pytest.raises(ConfigError, match=r"--set .*not valid YAML"):
        load_config("vod", [f"data.root=!!python/object/apply:os.system ['touch {marker}']"])
    assert not marker.exists()


_SAFE_TAGS = {t.rsplit(":", 1)[-1] for t in yaml.SafeLoader.yaml_constructors if t}  # null, bool, int, ..., map


@FUZZ
@given(name=st.text(alphabet="abcdefghijklmnopqrstuvwxyz_/.", min_size=1, max_size=12),
       prefix=st.sampled_from(["!", "!!"]), line=st.integers(0, 60))
def test_any_unknown_tag_is_a_config_error(tmp_path, name, prefix, line):
    if prefix == "!!" and name in _SAFE_TAGS:
        name = "not_" + name
    lines = commented_config("vod_mvfan").split("\n")  # the whole config, flat (mvfan/configs/vod_mvfan.yaml has a base:)
    values = [i for i, text in enumerate(lines) if re.match(r"^\s*[a-z_]+: \S", text)]
    i = values[line % len(values)]
    key, _, value = lines[i].partition(": ")
    lines[i] = f"{key}: {prefix}{name} {value}"
    path = tmp_path / "tagged.yaml"
    path.write_text("\n".join(lines), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value)


# --------------------------------------------------------------------------- checkpoints


def test_checkpoint_config_is_validated_like_a_yaml_file(tmp_path):
    raw = config_to_dict(load_config("vod_pointpillars"))
    raw["train"]["lr"] = 10**400  # an int too big for a float: OverflowError escaped before
    path = ckpt.save_checkpoint(tmp_path / "huge.pt", {"config": raw, "model": {}})
    state = ckpt.load_checkpoint(path)  # weights_only=True: plain data loads
    with pytest.raises(ConfigError, match=r"huge\.pt \(stored config\): train\.lr: expected a number within the float range"):
        ckpt.checkpoint_config(state, path)


# --------------------------------------------------------------------------- frame ids as file names


@pytest.fixture(scope="module")
def vod_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("untrusted") / "vod"
    write_dataset("vod", root, 2, seed=1, progress=False, val_fraction=0.0)
    return root


@pytest.fixture(scope="module")
def astyx_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("untrusted") / "astyx"
    write_dataset("astyx", root, 2, seed=1, progress=False, val_fraction=0.0)
    return root


def _write_one(fmt: str, out: Path, frame_id: str) -> None:
    if fmt == "vod":
        write_vod_detections(out, [Detections.empty(frame_id, VOD_DETECTION_CLASSES)], lambda _: VOD_REFERENCE_CALIB)
    else:
        write_astyx_detections(out, [Detections.empty(frame_id, ("Car",))])


@pytest.mark.parametrize("fmt", ["vod", "astyx"])
@pytest.mark.parametrize("frame_id", UNSAFE_IDS)
def test_detection_writers_refuse_path_like_frame_ids(tmp_path, fmt, frame_id):
    sandbox = tmp_path / "sandbox"
    out = sandbox / "run" / "detections"
    with pytest.raises(MvfanError, match="cannot be a file name"):
        _write_one(fmt, out, frame_id)
    assert files_under(sandbox) == [] and files_under(tmp_path) == []
    assert not Path("/tmp/mvfan-absolute.txt").exists() and not Path("/tmp/mvfan-absolute.json").exists()


@pytest.mark.parametrize("fmt", ["vod", "astyx"])
def test_detection_writers_stay_inside_their_folder(tmp_path, fmt):
    out = tmp_path / "sandbox" / "out"
    suffix = ".txt" if fmt == "vod" else ".json"

    @FUZZ
    @given(frame_id=ID_TEXT | st.sampled_from(UNSAFE_IDS))
    def property_holds(frame_id: str) -> None:
        before = set(files_under(tmp_path))
        try:
            _write_one(fmt, out, frame_id)
        except MvfanError as err:
            assert "cannot be a file name" in str(err)
            assert not PLAIN_ID.fullmatch(frame_id)
            assert set(files_under(tmp_path)) == before
            return
        assert PLAIN_ID.fullmatch(frame_id)
        assert set(files_under(tmp_path)) - before <= {out / f"{frame_id}{suffix}"}
        assert (out / f"{frame_id}{suffix}").resolve().parent == out.resolve()

    property_holds()


def test_predict_writer_refuses_unsafe_ids_before_writing(tmp_path, vod_root):
    ds = VodDataset(vod_root, "train")
    out = tmp_path / "sandbox" / "out"
    dets = [Detections.empty(ds.frame_ids[0], VOD_DETECTION_CLASSES), Detections.empty("../../escaped", VOD_DETECTION_CLASSES)]
    with pytest.raises(MvfanError, match=r"'\.\./\.\./escaped' cannot be a file name"):
        write_detection_files(ds, dets, out)
    # The safe frame only, inside out/, with the marker that the folder was left incomplete.
    assert set(files_under(tmp_path)) == {out / f"{ds.frame_ids[0]}.txt", out / INCOMPLETE}


def test_detection_reader_refuses_path_like_listed_ids(tmp_path):
    (tmp_path / "det").mkdir()
    (tmp_path / "det" / "00001.txt").write_text("")
    (tmp_path / "secret.txt").write_text("")
    with pytest.raises(DataFormatError, match=r"listed frame id '\.\./secret' cannot be a file name") as info:
        read_kitti_dir(tmp_path / "det", ["00001", "../secret"])
    assert info.value.path == str(tmp_path / "det")


def test_figures_refuse_path_like_frame_ids(tmp_path, vod_root):
    ds = VodDataset(vod_root, "train")
    frame = ds[0]
    cfg = load_config("vod_pointpillars")
    out = tmp_path / "sandbox" / "figures"
    evil = dataclasses.replace(frame, frame_id="../../escaped")
    with pytest.raises(MvfanError, match="figures: frame id '../../escaped' cannot be a file name"):
        render_figures(cfg, [(evil, Detections.empty(evil.frame_id, VOD_DETECTION_CLASSES))], out, score_threshold=0.1)
    assert files_under(tmp_path) == []
    paths = render_figures(cfg, [(frame, Detections.empty(frame.frame_id, VOD_DETECTION_CLASSES))], out, score_threshold=0.1)
    assert paths == [out / f"{frame.frame_id}.png"] and files_under(tmp_path) == paths


# --------------------------------------------------------------------------- split lists


def _first_bad_line(lines: List[str]) -> int:
    for number, raw in enumerate("\n".join(lines).splitlines(), start=1):
        token = raw.strip()
        if token and not PLAIN_ID.fullmatch(token):
            return number
    return 0


@pytest.mark.parametrize("fmt", ["vod", "astyx"])
def test_split_lists_refuse_path_like_ids(tmp_path, fmt, vod_root, astyx_root):
    root = vod_root if fmt == "vod" else astyx_root
    real_ids = (root / "ImageSets" / "train.txt").read_text().split()
    split_file = root / "ImageSets" / "fuzz.txt"

    @FUZZ
    @given(lines=st.lists(st.sampled_from(real_ids) | st.sampled_from(UNSAFE_IDS) | ID_TEXT, min_size=1, max_size=6, unique=True))
    def property_holds(lines: List[str]) -> None:
        write_split(root, "fuzz", lines)
        try:
            ds = VodDataset(root, "fuzz") if fmt == "vod" else AstyxDataset(root, "fuzz")
        except DataFormatError as err:
            assert err.path == str(split_file) and err.line is not None, err
            bad = _first_bad_line(lines)
            if bad:  # the first path-like id is what the error names (duplicates after stripping may come first)
                assert err.line <= bad, err
            return
        assert all(PLAIN_ID.fullmatch(i) for i in ds.frame_ids) and set(ds.frame_ids) <= set(real_ids)

    try:
        property_holds()
    finally:
        split_file.unlink(missing_ok=True)


def test_atomic_writes_never_follow_a_planted_temp_symlink(tmp_path):
    """A `<file>.tmp` symlink planted in an output folder must not redirect the write outside it."""
    import os

    from mvfan.io import write_atomic

    out, victim = tmp_path / "out", tmp_path / "victim.txt"
    out.mkdir()
    victim.write_text("keep")
    os.symlink(victim, out / "00001.txt.tmp")
    write_atomic(out / "00001.txt", "new")
    assert victim.read_text() == "keep"
    assert (out / "00001.txt").read_text() == "new" and not (out / "00001.txt").is_symlink()
    assert not (out / "00001.txt.tmp").exists()


def test_nested_yaml_aliases_are_checked_in_linear_time(tmp_path):
    """A "billion laughs" file (10 levels of 9 aliases: 9**10 leaves) is refused at once, not expanded."""
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 11)]
    path = tmp_path / "laughs.yaml"
    path.write_text("\n".join(lines + ["data:", "  classes: *a10"]) + "\n")
    with pytest.raises(ConfigError, match="laughs.yaml"):
        load_config(path)


@pytest.mark.parametrize("value", ["!!int abc", "!!timestamp astyx", "!!bool maybe", "[" * 3000])
def test_set_overrides_that_yaml_cannot_build_are_config_errors(value):
    """`--set` values go through the same safe loader as files: no PyYAML exception escapes."""
    with pytest.raises(ConfigError, match=r"--set .*not valid YAML"):
        load_config("vod_mvfan", [f"train.lr={value}"])
