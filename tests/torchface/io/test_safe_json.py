"""Bounded JSON: deep nesting, huge text and syntax errors are errors naming the source."""

from __future__ import annotations

import pytest

from torchface.errors import TorchfaceError
from torchface.io.safe_json import loads_bounded, nesting_depth, read_json_file


@pytest.mark.parametrize("depth", [33, 900, 100_000])
def test_deep_nesting_is_an_error_not_a_recursion_error(depth) -> None:
    with pytest.raises(TorchfaceError, match="f.json: JSON nested too deeply"):
        loads_bounded("[" * depth + "]" * depth, "f.json")


def test_within_bounds_parses() -> None:
    assert loads_bounded("[" * 32 + "]" * 32, "f") is not None
    assert loads_bounded('{"a": [1, {"b": 2}]}', "f") == {"a": [1, {"b": 2}]}


def test_syntax_error_has_line_and_column() -> None:
    with pytest.raises(TorchfaceError, match=r"f.json: not valid JSON \(line 2, column 5"):
        loads_bounded('{"a":\n    ,}', "f.json")


def test_size_bound(tmp_path) -> None:
    with pytest.raises(TorchfaceError, match="more than the 10 allowed"):
        loads_bounded("[" + "1," * 10 + "1]", "f", max_bytes=10)
    p = tmp_path / "big.json"
    p.write_text("[" + "0," * 100 + "0]")
    with pytest.raises(TorchfaceError, match="big.json: JSON file of 203 bytes"):
        read_json_file(p, max_bytes=100)
    with pytest.raises(TorchfaceError, match="absent.json: no such file"):
        read_json_file(tmp_path / "absent.json")
    p.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(TorchfaceError, match="big.json: cannot read"):
        read_json_file(p)


def test_nesting_depth_counts_containers() -> None:
    assert nesting_depth(1, 5) == 0
    assert nesting_depth([], 5) == 1
    assert nesting_depth({"a": [[{}]]}, 10) == 4
    assert nesting_depth([[[[[[1]]]]]], 3) == 4  # stops once past the limit
