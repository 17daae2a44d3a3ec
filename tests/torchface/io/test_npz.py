"""The checked .npz reader: damaged and forged archives give a TorchfaceError naming file and
member before anything large is allocated; genuine archives (stored, deflated, Fortran order,
big-endian) read back exactly what numpy wrote."""

from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

from bench.fuzz_targets.files import forge_size, npy_member, npy_of, npz_bytes, replace_member
from torchface.errors import TorchfaceError
from torchface.io.npz import NpzLimits, NpzReader

DEFAULT = NpzLimits()


class MyError(TorchfaceError):
    pass


def good(tmp_path: Path) -> Path:
    p = tmp_path / "a.npz"
    np.savez(p, x=np.arange(12, dtype=np.float32).reshape(3, 4), s=np.array("hello"), k=np.array(7))
    return p


def read_all(path: Path, limits: NpzLimits = DEFAULT) -> dict[str, np.ndarray]:
    with NpzReader(path, MyError, limits, "test file") as z:
        return {k: z.array(k) for k in z.files}


def expect_error(path: Path, match: str, limits: NpzLimits = DEFAULT) -> MyError:
    with pytest.raises(MyError, match=match) as e:
        read_all(path, limits)
    assert str(path) in str(e.value)
    return e.value


def test_genuine_archive_reads_back(tmp_path) -> None:
    p = good(tmp_path)
    got = read_all(p)
    np.testing.assert_array_equal(got["x"], np.arange(12, dtype=np.float32).reshape(3, 4))
    assert got["x"].flags.writeable
    with NpzReader(p, MyError) as z:
        assert z.string("s") == "hello" and z.integer("k") == 7 and z.number("k") == 7.0
        assert z.files == ("x", "s", "k") and "x" in z and "y" not in z


@pytest.mark.parametrize("how", ["deflated", "fortran", "big-endian", "npy 2.0"])
def test_legitimate_variants_read_the_same_values(tmp_path, how) -> None:
    x = np.arange(24, dtype=np.float64).reshape(2, 3, 4) / 7
    if how == "deflated":
        raw = npz_bytes({"x": npy_of(x)}, deflate=True)
    elif how == "fortran":
        raw = npz_bytes({"x": npy_of(np.asfortranarray(x))})
    elif how == "big-endian":
        raw = npz_bytes({"x": npy_of(x.astype(">f8"))})
    else:
        raw = npz_bytes({"x": npy_member(x.shape, "<f8", x.tobytes(), version=(2, 0))})
    p = tmp_path / "v.npz"
    p.write_bytes(raw)
    got = read_all(p)["x"]
    np.testing.assert_array_equal(got, x)
    assert got.dtype.isnative


@pytest.mark.parametrize("cut", [0, 10, 30, 100, 200, -60, -22, -1])
def test_truncated_anywhere(tmp_path, cut) -> None:
    p = good(tmp_path)
    data = p.read_bytes()
    p.write_bytes(data[:cut] if cut else b"")
    expect_error(p, "a.npz: ")


def test_bad_crc(tmp_path) -> None:
    p = good(tmp_path)
    data = bytearray(p.read_bytes())
    at = data.find(np.arange(12, dtype=np.float32).tobytes())
    data[at + 5] ^= 0xFF
    p.write_bytes(bytes(data))
    expect_error(p, r"member 'x': .*Bad CRC-32")


@pytest.mark.parametrize(
    ("member", "match"),
    [
        (npy_member((2,), "|O", pickle.dumps([1, 2])), "Python objects"),
        (npy_member((20000, 20000, 3), "|u1", b"\0" * 1000), "shape \\(20000, 20000, 3\\) .* more than the"),
        (npy_member((2000, 2000, 3), "|u1", b"\0" * 1000), "header claims shape \\(2000, 2000, 3\\)"),
        (npy_member((3,), [("a", "<f4")], b"\0" * 12), "not plain numbers"),
        (npy_member((3,), "|V4", b"\0" * 12), "not plain numbers"),
        (npy_member((3,), "<f8", b"\0" * 8), "truncated or damaged"),
        (npy_member((-1, 3), "<f8", b""), "not a readable .npy array|not a tuple of sizes"),
        (npy_member((3,), "<f8", b"\0" * 24, header="[1, 2]"), "not a readable .npy array"),
        (npy_member((3,), "<f8", b"\0" * 24, header="{'descr': '<f8', 'shape': ((("), "not a readable"),
        (npy_member((3,), "<f8", b"\0" * 24, version=(3, 0)), "version \\(3, 0\\) is not supported"),
        (b"\x93NUMPX\x01\x00", "not a readable .npy array"),
        (b"", "not a readable .npy array"),
        (npy_member((2,), "|b1", b"\x00\x02"), "bytes other than 0 and 1"),
        (npy_member((), "<U1", (0x110000).to_bytes(4, "little")), "outside Unicode"),
        (npy_member((1,) * 20, "<f8", b"\0" * 8), "20 dimensions"),
    ],
    ids=[
        "object",
        "huge-shape",
        "large-shape",
        "structured",
        "void",
        "short-data",
        "negative-dim",
        "header-not-dict",
        "header-syntax",
        "npy-3.0",
        "bad-magic",
        "empty",
        "bool-2",
        "unicode",
        "ndim",
    ],
)
def test_crafted_members_are_refused_naming_the_member(tmp_path, member, match) -> None:
    p = tmp_path / "c.npz"
    p.write_bytes(replace_member(good(tmp_path).read_bytes(), "x", member))
    e = expect_error(p, match)
    assert "member 'x'" in str(e)


def test_forged_deflate_size_refused_before_decompressing(tmp_path) -> None:
    p = tmp_path / "f.npz"
    p.write_bytes(forge_size(npz_bytes({"x": npy_of(np.zeros(1000))}, deflate=True), "x", 2**31))
    expect_error(p, "more than deflate can expand|allowed per array")


def test_limits_refuse_large_but_genuine_members(tmp_path) -> None:
    p = tmp_path / "l.npz"
    np.savez(p, x=np.zeros(1000))
    expect_error(p, "allowed", NpzLimits(max_array_bytes=4000))
    expect_error(p, "allowed", NpzLimits(max_total_bytes=4000))


def test_archive_level_damage(tmp_path) -> None:
    x = npy_of(np.zeros(3))
    p = tmp_path / "d.npz"
    p.write_bytes(npz_bytes([("x", x), ("x", x)]))
    expect_error(p, "appears twice")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("notes.txt", b"hi")
    p.write_bytes(buf.getvalue())
    expect_error(p, "'notes.txt' is not a .npy array")
    p.write_bytes(b"PK\x03\x04 garbage")
    expect_error(p, "not a readable test file")
    with pytest.raises(MyError, match="no such test file"):
        NpzReader(tmp_path / "absent.npz", MyError, what="test file")
    with pytest.raises(MyError, match="not a regular file"):
        NpzReader(tmp_path, MyError, what="test file")


def test_typed_accessors_name_expected_and_actual(tmp_path) -> None:
    p = good(tmp_path)
    with NpzReader(p, MyError) as z:
        with pytest.raises(
            MyError, match=r"member 's': expected a integer array, got <U5 array of shape \(\)"
        ):
            z.integer("s")
        with pytest.raises(MyError, match=r"member 'x': expected shape \(\), got \(3, 4\)"):
            z.number("x")
        with pytest.raises(MyError, match=r"member 'k': value 7 outside \[0, 5\]"):
            z.integer("k", 0, 5)
        with pytest.raises(MyError, match="lacks the array 'nope'"):
            z.array("nope")
        with pytest.raises(MyError, match=r"member 'x': expected shape \(\*, 3\), got \(3, 4\)"):
            z.check("x", shape=(None, 3))
        with pytest.raises(MyError, match=r"member 's': not valid JSON \(line 1, column 1"):
            z.json("s")
