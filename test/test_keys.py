import gtsam
import pytest

from vio_backend.core.keys import symbol_chr, symbol_index


@pytest.mark.parametrize("char", ["x", "v", "b", "l"])
@pytest.mark.parametrize("index", [0, 1, 12, 2**31 + 5, 2**56 - 1])
def test_symbol_keys_read_as_the_wheel_reads_them(char, index):
    key = gtsam.symbol(char, index)
    assert symbol_chr(key) == char == chr(gtsam.Symbol(key).chr())
    assert symbol_index(key) == index == gtsam.Symbol(key).index()
