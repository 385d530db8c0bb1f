"""GTSAM symbol keys read as integers.

A ``gtsam.Symbol`` key is its character in the top 8 bits and its index in the other 56.
Reading them with arithmetic instead of building a ``gtsam.Symbol`` per key is twenty
times cheaper, and the bookkeeping of a fixed-lag window reads a few hundred keys several
times a keyframe (``test_keys`` checks the encoding against the wheel's).
"""
from __future__ import annotations

INDEX_BITS = 56
INDEX_MASK = (1 << INDEX_BITS) - 1


def symbol_chr(key: int) -> str:
    """The character of a symbol key ('x' of x12)."""
    return chr(key >> INDEX_BITS)


def symbol_index(key: int) -> int:
    """The index of a symbol key (12 of x12)."""
    return key & INDEX_MASK
