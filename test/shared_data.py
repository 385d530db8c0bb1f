"""Where the tests find the shared EuRoC material (optional: CI has only the repository).

Set VIO_SHARED_DATA to its folder; by default it is ``shared/data`` next to the repository.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest


def shared_data() -> Path:
    default = Path(__file__).resolve().parents[2] / "shared" / "data"
    return Path(os.environ.get("VIO_SHARED_DATA", default))


def euroc_sequence(name: str) -> Path:
    """The EuRoC ASL folder of a sequence, or skip the test with the reason."""
    folder = shared_data() / "euroc" / name
    if not (folder / "mav0").is_dir():
        pytest.skip(f"shared EuRoC data not found at {folder} (set VIO_SHARED_DATA)")
    return folder
