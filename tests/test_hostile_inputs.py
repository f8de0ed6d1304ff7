"""Hostile or careless inputs to the library's readers (issue 29, "should fix"): each gives the
subsystem's DytactError naming the file and field, before any large allocation, never a traceback."""
from __future__ import annotations

import json
import shutil
import struct
import warnings
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from dytact_core.capture import image_header, load_capture, read_ply, save_capture
from dytact_core.errors import BagError, CaptureError, ConfigError, CaptureWarning
from dytact_core.importers import ImportOptions, read_source
from dytact_core.importers.common import integer, read_color, read_grey, read_json, read_yaml
from dytact_core.jsonio import loads_json

from test_capture import H, W, make_capture
from test_import_support import write_dexycb, write_hocap, write_mano_dir, write_manus

NESTED = "[" * 100_000 + "]" * 100_000  # 200 KB that json.loads cannot parse without a RecursionError


@pytest.fixture
def saved(tmp_path) -> Path:
    return save_capture(make_capture(with_gt=False), tmp_path / "cap")


# --- JSON nested too deeply ---------------------------------------------------------------------
@pytest.mark.parametrize("name", ["cameras.json", "capture.json"])
def test_deeply_nested_capture_json_is_a_capture_error(saved, name):
    (saved / name).write_text(NESTED)
    with pytest.raises(CaptureError, match=rf"cap/{name}: not valid JSON \(nested too deeply to parse\)"):
        load_capture(saved)


def test_every_json_reader_turns_deep_nesting_into_its_error(tmp_path):
    from dytact_nodes.batch import finished
    from dytact_nodes.msg.outputs import config_from_text
    from dytact_nodes.nodes.ready import parse_ready

    (tmp_path / "meta.json").write_text(NESTED)
    with pytest.raises(CaptureError, match=r"meta\.json: not valid JSON \(nested too deeply"):
        read_json(tmp_path / "meta.json")
    with pytest.raises(BagError, match=r"^/dytact/fit/config: not valid JSON \(nested too deeply"):
        config_from_text(NESTED, "/dytact/fit/config")
    assert parse_ready(NESTED) is None  # a hostile readiness message is not one, and does not raise
    out = tmp_path / "fit"
    out.mkdir()
    (out / "summary.json").write_text(NESTED)
    with pytest.raises(ConfigError, match=r"summary\.json: not valid JSON \(nested too deeply to parse\); "
                                          r"remove the folder or pass --overwrite"):
        finished(out, config={"seed": 0})
    # Bytes that are not UTF-8 are the same kind of error.
    with pytest.raises(BagError, match=r"^rec: not valid JSON \('utf-8' codec"):
        loads_json(b'{"a": "\xff"}', "rec", BagError)


def test_deeply_nested_yaml_is_a_capture_error(tmp_path):
    (tmp_path / "meta.yml").write_text(NESTED)
    with pytest.raises(CaptureError, match=r"meta\.yml: not valid YAML \(nested too deeply to parse\)"):
        read_yaml(tmp_path / "meta.yml")


# --- image headers: size before decoding, content against the name ------------------------------
def _png_header(width: int, height: int) -> bytes:
    """A PNG signature and IHDR chunk (8-bit RGB), then one empty IDAT and IEND: a few dozen bytes."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")


def _jpeg(width: int, height: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((height, width, 3), 90, np.uint8))
    assert ok
    return buf.tobytes()


def test_headers_give_the_declared_size():
    assert image_header(_png_header(20000, 20000)) == ("PNG", 20000, 20000)
    assert image_header(_jpeg(24, 8)) == ("JPEG", 24, 8)
    ok, png = cv2.imencode(".png", np.zeros((5, 7), np.uint8))
    assert image_header(png.tobytes()) == ("PNG", 7, 5)
    assert image_header(b"BM" + bytes(60)) is None  # BMP: neither PNG nor JPEG
    assert image_header(_png_header(0, 5)) is None
    assert image_header(_jpeg(24, 8)[:20]) is None  # cut before the frame header


def test_png_declaring_a_huge_size_is_refused_before_decoding(saved, monkeypatch):
    (saved / "images" / "cam1" / "000000.png").write_bytes(_png_header(20000, 20000))
    decoded = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: decoded.append(len(buf)) or real(buf, flags))
    with pytest.raises(CaptureError, match=rf"images/cam1/000000\.png: field 'image' has shape \(20000, 20000, 3\) "
                                           rf"\(its PNG header\), but camera 'cam1' in cameras\.json is {W}x{H} "
                                           r".*not decoded"):
        load_capture(saved)
    # Only the images before it (cam0 of frame 0) were decoded, never the 20000 x 20000 one.
    assert len(decoded) == 1


def test_jpeg_bytes_named_png_load_with_a_warning(saved):
    path = saved / "images" / "cam0" / "000001.png"
    path.write_bytes(_jpeg(W, H))
    with pytest.warns(CaptureWarning, match=r"images/cam0/000001\.png: the file holds JPEG data, not PNG as its "
                                            r"name says; read as JPEG \(lossy"):
        capture = load_capture(saved)
    assert capture.frames[1].images[0].shape == (H, W, 3)
    # A capture in its own form loads without that warning.
    path.write_bytes(cv2.imencode(".png", np.zeros((H, W, 3), np.uint8))[1].tobytes())
    with warnings.catch_warnings():
        warnings.simplefilter("error", CaptureWarning)
        load_capture(saved)


def test_image_of_another_format_is_refused(saved):
    ok, bmp = cv2.imencode(".bmp", np.zeros((H, W, 3), np.uint8))
    (saved / "masks" / "cam0" / "000002.png").write_bytes(bmp.tobytes())
    with pytest.raises(CaptureError, match=r"masks/cam0/000002\.png: not a readable PNG image \(no PNG or JPEG "
                                           r"header with a size; first bytes b'BM"):
        load_capture(saved)


def test_importer_images_are_checked_against_the_expected_size_before_decoding(tmp_path, monkeypatch):
    jpg, png = tmp_path / "color_000000.jpg", tmp_path / "mask_000000.png"
    jpg.write_bytes(_jpeg(24, 8))
    png.write_bytes(_png_header(20000, 20000))
    assert read_color(jpg, (24, 8)).shape == (8, 24, 3)
    monkeypatch.setattr(cv2, "imdecode", lambda *a: pytest.fail("decoded an image of the wrong size"))
    with pytest.raises(CaptureError, match=r"color_000000\.jpg: image is 24x8 \(its JPEG header\), expected 32x8; "
                                           r"not decoded"):
        read_color(jpg, (32, 8))
    with pytest.raises(CaptureError, match=r"mask_000000\.png: image is 20000x20000 \(its PNG header\), expected "
                                           r"640x480; not decoded"):
        read_grey(png, (640, 480))


# --- PLY counts against the file's size ---------------------------------------------------------
def test_ascii_ply_declaring_more_vertices_than_lines_is_refused(tmp_path):
    path = tmp_path / "object_init.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 99999999999\nproperty double x\nproperty double y\n"
                    "property double z\nend_header\n0 0 0\n1 1 1\n")
    with pytest.raises(CaptureError, match=r"object_init\.ply: field 'vertex' is truncated: 99999999999 vertices "
                                           r"declared, the file has 2 lines after the header"):
        read_ply(path)
    # The count the file holds still loads (the last line without its newline counts too).
    path.write_text(path.read_text().replace("99999999999", "2").rstrip("\n"))
    points, colors = read_ply(path)
    np.testing.assert_array_equal(points, [[0, 0, 0], [1, 1, 1]])


def test_binary_ply_declaring_more_vertices_than_bytes_is_refused(tmp_path):
    path = tmp_path / "object_init.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999999\nproperty double x\n"
                     b"property double y\nproperty double z\nend_header\n" + bytes(48))
    with pytest.raises(CaptureError, match=r"field 'vertex' is truncated: 99999999999 vertices declared, 2 present"):
        read_ply(path)


# --- importers: fields that must be integers ----------------------------------------------------
@pytest.mark.parametrize("value, ok", [(5, 5), ("12", 12), (3.0, 3), ("five", None), (2.5, None), (True, None),
                                       (-1, None), (None, None), ([5], None), (float("nan"), None), ("9" * 40, None)])
def test_integer_fields(value, ok):
    if ok is not None:
        assert integer(value, Path("meta.yml"), "num_frames") == ok
    else:
        with pytest.raises(CaptureError, match=r"meta\.yml: field 'num_frames' is .*, expected an integer >= 0"):
            integer(value, Path("meta.yml"), "num_frames")


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("sources")
    mano = write_mano_dir(root / "mano")
    dexycb, _ = write_dexycb(root / "dexycb", mano)
    hocap, _ = write_hocap(root / "hocap", mano)
    manus, videos, mesh, _ = write_manus(root / "manus", mano)
    return root, mano, {"dexycb": dexycb, "hocap": hocap, "manus": (manus, videos, mesh)}


def _copy_source(sources, name: str, tmp_path: Path) -> Path:
    root, _, seqs = sources
    seq = seqs[name][0] if name == "manus" else seqs[name]
    shutil.copytree(root / name, tmp_path / name)
    return tmp_path / name / seq.relative_to(root / name)


def test_dexycb_meta_with_a_word_for_a_count(sources, tmp_path):
    seq = _copy_source(sources, "dexycb", tmp_path)
    meta = yaml.safe_load((seq / "meta.yml").read_text())
    options = ImportOptions(mano_dir=sources[1], object_points=50)
    for field, value, match in [("num_frames", "five", r"field 'num_frames' is 'five', expected an integer >= 1"),
                                ("ycb_grasp_ind", 7, r"field 'ycb_grasp_ind' is 7, but field 'ycb_ids' has"),
                                ("serials", "abc", r"field 'serials' is 'abc', expected a list")]:
        (seq / "meta.yml").write_text(yaml.safe_dump({**meta, field: value}))
        with pytest.raises(CaptureError, match=rf"meta\.yml: {match}"):
            read_source("dexycb", seq, options)


def test_hocap_meta_with_a_word_for_a_size(sources, tmp_path):
    seq = _copy_source(sources, "hocap", tmp_path)
    meta = json.loads((seq / "meta.json").read_text())
    options = ImportOptions(mano_dir=sources[1], object_points=50)
    for change, match in [({"num_frames": "many"}, r"field 'num_frames' is 'many', expected an integer >= 1"),
                          ({"realsense": {**meta["realsense"], "width": 640.5}},
                           r"field 'realsense.width' is '640.5', expected an integer >= 1"),
                          ({"realsense": "d435"}, r"expected a mapping with fields \['serials', 'width', 'height'\]")]:
        (seq / "meta.json").write_text(json.dumps({**meta, **change}))
        with pytest.raises(CaptureError, match=rf"meta\.json: {match}"):
            read_source("hocap", seq, options)


def test_manus_calibration_with_a_fractional_image_size(sources, tmp_path):
    seq = _copy_source(sources, "manus", tmp_path)
    _, videos, mesh = sources[2]["manus"]
    calib = seq.parent.parent / "calib.object" / "optim_params.txt"
    lines = calib.read_text().splitlines()
    row = next(i for i, line in enumerate(lines) if line.strip() and not line.startswith("#"))
    parts = lines[row].split()
    parts[1] = "640.5"  # the width column
    lines[row] = " ".join(parts)
    calib.write_text("\n".join(lines) + "\n")
    with pytest.raises(CaptureError, match=r"optim_params\.txt: field 'width' is '640.5', expected an integer >= 1"):
        read_source("manus", seq, ImportOptions(mano_dir=sources[1], videos=videos, object_mesh=mesh,
                                                object_points=50))


# --- ranges checked before any work -------------------------------------------------------------
@pytest.mark.parametrize("change, match", [
    ({"iterations": 99999999999999999999999}, r"field 'iterations' must be at most 1000000, got 99999999999999999999999"),
    ({"surfels_per_face": 10**6}, r"field 'surfels_per_face' must be at most 64"),
    ({"threads": 10**20}, r"field 'threads' must be at most 1024"),
    ({"seed": -5}, r"field 'seed' must be an integer in \[0, 2\*\*32\), got -5"),
    ({"seed": 2**32}, r"field 'seed' must be an integer in \[0, 2\*\*32\), got 4294967296"),
])
def test_fit_config_ranges(change, match):
    from dytact_core.fit import preset

    with pytest.raises(ConfigError, match=rf"FitConfig: {match}"):
        preset("tiny", **change)


def test_fit_config_bounds_are_what_the_generators_accept():
    import torch

    from dytact_core.fit import preset
    from dytact_core.fit.config import MAX_ITERATIONS, SEED_LIMIT

    top = preset("tiny", seed=SEED_LIMIT - 1, iterations=MAX_ITERATIONS)
    # The largest seed, and the largest seed the cycled frame order derives from it, seed torch.
    torch.Generator().manual_seed(top.seed)
    torch.Generator().manual_seed(top.seed * 1_000_003 + MAX_ITERATIONS)
    np.random.default_rng(top.seed)


@pytest.fixture
def dytact(monkeypatch):
    from dytact_nodes import cli

    monkeypatch.setattr(cli, "COMMAND_MODULES", ["dytact_core.fit.cli", "dytact_core.synth.cli"])
    return cli.main


@pytest.mark.parametrize("option, match", [
    (["--iterations", "99999999999999999999999"], "field 'iterations' must be at most 1000000"),
    (["--seed", "-5"], "field 'seed' must be an integer in [0, 2**32), got -5"),
])
def test_fit_cli_refuses_ranges_before_reading_the_capture(tmp_path, dytact, capsys, option, match, monkeypatch):
    import dytact_core.capture

    monkeypatch.setattr(dytact_core.capture, "load_capture", lambda *a, **k: pytest.fail("the capture was read"))
    assert dytact(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--preset", "tiny", *option]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_synth_refuses_huge_resolutions(tmp_path, dytact, capsys):
    from dytact_core.synth import SynthConfig

    with pytest.raises(ConfigError, match=r"synth: field 'width' must be at most 8192 pixels, got 100000"):
        SynthConfig(width=100_000, height=100_000).validate()
    SynthConfig(width=8192, height=16).validate()
    assert dytact(["synth", "--out", str(tmp_path / "s"), "--resolution", "100000x100000"]) == 2
    err = capsys.readouterr().err
    assert "field 'width' must be at most 8192 pixels" in err and "Traceback" not in err
    assert not (tmp_path / "s").exists()
