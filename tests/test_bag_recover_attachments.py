"""A damaged attachment is damage: `bag recover` leaves it out and says so, `bag info` names it.

Each MCAP attachment record ends with a CRC-32 of the fields before it. A
recovered bag used to carry a corrupt attachment with a fresh CRC computed
from its corrupt bytes, after which the damage could no longer be detected.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import pytest

from dytact_core.errors import BagError
from dytact_nodes import cli
from dytact_nodes.bag.mcap import BagReader, recover_bag

from folder_hash import tree_hash
from test_bag_support import make_capture_dir

_FOOTER = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, summary CRC
_MAGIC = 8


@pytest.fixture
def dytact(monkeypatch):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ["dytact_nodes.cli.bag"])
    return cli.main


def _attachment_fields(data: bytes, name: str) -> tuple[int, int, int]:
    """(record body start, data start, data length) of the attachment `name`, found by a linear walk."""
    pos = _MAGIC
    while pos < len(data):
        op, n = struct.unpack_from("<BQ", data, pos)
        body = pos + 9
        if op == 0x09:
            p = body + 16
            (k,) = struct.unpack_from("<I", data, p)
            found = data[p + 4:p + 4 + k].decode()
            p += 4 + k
            (m,) = struct.unpack_from("<I", data, p)
            p += 4 + m
            (size,) = struct.unpack_from("<Q", data, p)
            if found == name:
                return body, p + 8, size
        pos = body + n
    raise AssertionError(f"no attachment {name!r}")


def _damage(bag: Path, name: str = "gt.npz", flips: int = 5) -> None:
    """Flip `flips` bytes in the middle of the attachment's data (the issue's case)."""
    data = bytearray(bag.read_bytes())
    _, start, size = _attachment_fields(bytes(data), name)
    for k in range(flips):
        data[start + size // 2 + k] ^= 0xFF
    bag.write_bytes(bytes(data))


def _no_summary(bag: Path) -> None:
    """What a killed recorder leaves: the data section (attachments included), no summary, no footer."""
    data = bag.read_bytes()
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - _MAGIC - _FOOTER + 9)
    bag.write_bytes(data[:summary_start])


@pytest.fixture(params=["none", "zstd"])
def capture_bag(request, tmp_path, dytact):
    """A capture bag (ground truth attached as gt.npz and gt/...), uncompressed or compressed, as the issue
    made it: small chunks."""
    src = make_capture_dir(tmp_path / "src")
    bag = tmp_path / "in.mcap"
    assert dytact(["bag", "from-capture", str(src), str(bag), "--compression", request.param,
                   "--chunk-size", "20000"]) == 0
    with BagReader(bag) as r:
        attached = r.attachments()
    assert "gt.npz" in attached and len(attached) >= 2
    return src, bag, attached


@pytest.mark.parametrize("layout", ["summary", "no summary"])
def test_recover_leaves_a_corrupt_attachment_out_and_says_so(tmp_path, capture_bag, dytact, capsys, layout):
    _, bag, attached = capture_bag
    _damage(bag)
    if layout == "no summary":
        _no_summary(bag)
    out = tmp_path / "fixed.mcap"
    capsys.readouterr()
    assert dytact(["bag", "recover", str(bag), str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].endswith(f", {len(attached) - 1} attachments, 1 metadata records")
    assert "corrupt_attachment 1" in printed[1]
    assert printed[2] == "left out (corrupt, CRC mismatch or malformed): attachment 'gt.npz'"
    # The recovered bag holds the intact attachments, byte for byte, and not the corrupt one.
    with BagReader(out, strict=True) as r:
        assert r.attachments() == {k: v for k, v in attached.items() if k != "gt.npz"}


@pytest.mark.parametrize("layout", ["summary", "no summary"])
def test_info_names_a_corrupt_attachment(capture_bag, dytact, capsys, layout):
    _, bag, attached = capture_bag
    _damage(bag)
    if layout == "no summary":
        _no_summary(bag)
    capsys.readouterr()
    assert dytact(["bag", "info", str(bag)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert f"Attachments:       {len(attached) - 1} (gt/" in "\n".join(lines)
    assert "Corrupt:           attachment 'gt.npz' (CRC mismatch or malformed)" in lines
    damage = [line for line in lines if line.startswith("Damage (skipped):")]
    assert len(damage) == 1 and "corrupt_attachment 1" in damage[0]
    if layout == "summary":  # (a strict reader refuses a file without one at once)
        with BagReader(bag, strict=True) as r, pytest.raises(
                BagError, match=r"in\.mcap: attachment at offset \d+ is corrupt \(attachment 'gt\.npz': CRC mismatch"):
            r.attachments()


def test_intact_attachments_pass_the_check(tmp_path, capture_bag, dytact, capsys):
    _, bag, attached = capture_bag
    result = recover_bag(bag, tmp_path / "fixed.mcap")
    assert result.left_out == [] and not result.skipped and result.attachments == len(attached)
    with BagReader(tmp_path / "fixed.mcap", strict=True) as r:
        assert r.attachments() == attached
    capsys.readouterr()
    assert dytact(["bag", "info", str(bag)]) == 0
    text = capsys.readouterr().out
    assert "Corrupt:" not in text and "Damage" not in text


def test_a_crc_of_zero_means_none_was_computed(tmp_path, capture_bag):
    """The MCAP spec: a CRC field of 0 asks readers not to check."""
    _, bag, attached = capture_bag
    data = bytearray(bag.read_bytes())
    _, start, size = _attachment_fields(bytes(data), "gt.npz")
    data[start + size:start + size + 4] = b"\0\0\0\0"
    bag.write_bytes(bytes(data))
    with BagReader(bag, strict=True) as r:
        assert r.attachments() == attached


def test_the_crc_covers_the_name_and_times_too(tmp_path, capture_bag):
    _, bag, attached = capture_bag
    data = bytearray(bag.read_bytes())
    body, start, size = _attachment_fields(bytes(data), "gt.npz")
    (crc,) = struct.unpack_from("<I", data, start + size)
    assert crc == zlib.crc32(bytes(data[body:start + size]))  # what the check recomputes
    data[body] ^= 0x01  # the log time's first byte
    bag.write_bytes(bytes(data))
    with BagReader(bag) as r:
        assert set(r.attachments()) == set(attached) - {"gt.npz"} and r.corrupt_attachments == ["gt.npz"]


def test_to_capture_refuses_corrupt_ground_truth_unless_skip_bad(tmp_path, capture_bag, dytact, capsys):
    src, bag, _ = capture_bag
    _damage(bag)
    capsys.readouterr()
    assert dytact(["bag", "to-capture", str(bag), str(tmp_path / "back")]) == 2
    assert (f"dytact bag: error: {bag}: ground-truth attachment 'gt.npz' is corrupt (CRC mismatch or malformed); "
            "--skip-bad writes the capture without its ground truth") in capsys.readouterr().err
    assert not (tmp_path / "back").exists()
    assert dytact(["bag", "to-capture", "--skip-bad", str(bag), str(tmp_path / "back")]) == 0
    out = capsys.readouterr().out
    assert "ground truth no" in out and "corrupt_attachment 1" in out
    assert not (tmp_path / "back" / "gt.npz").exists() and not (tmp_path / "back" / "gt").exists()
    # Everything else is the capture as it was.
    for part in ("images", "masks"):
        assert tree_hash(tmp_path / "back" / part) == tree_hash(src / part)
