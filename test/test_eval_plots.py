"""The plots write real PNGs, with or without ground truth, and need no display."""
from __future__ import annotations

import os
import struct
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Optional

import numpy as np
import pytest

from vio_backend.core.geometry import rot_to_quat, so3_exp
from vio_backend.eval.plots import plot_errors_with_bounds, plot_trajectory

from vio_backend.io.groundtruth import Trajectory

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    """Width and height from the IHDR chunk, after checking the signature."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def circle(n: int = 300, t0_ns: int = 1_403_715_273_262_142_976, yaw0: float = 0.0,
           offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Trajectory:
    t = np.arange(n) * 0.05
    yaw = yaw0 + 0.2 * t
    p = np.column_stack([np.cos(yaw), np.sin(yaw), 1.0 + 0.2 * np.sin(t)]) + offset
    q = np.array([rot_to_quat(so3_exp(np.array([0.0, 0.0, y]))) for y in yaw])
    return Trajectory(t_ns=t0_ns + np.round(t * 1e9).astype(np.int64), positions=p,
                      quats_xyzw=q, velocities=None)


def test_trajectory_plot_with_ground_truth(tmp_path: Path) -> None:
    gt = circle()
    est = circle(yaw0=0.5, offset=(0.3, -0.2, 0.0))
    out = plot_trajectory(tmp_path / "sub" / "trajectory.png", est, gt, title="test run")
    assert out == tmp_path / "sub" / "trajectory.png"
    assert png_size(out) == (1200, 500)
    assert out.stat().st_size > 20_000


@pytest.mark.parametrize("reference", [None, "disjoint"])
def test_trajectory_plot_without_usable_ground_truth(tmp_path: Path,
                                                     reference: Optional[str]) -> None:
    est = circle()
    gt = circle(t0_ns=int(est.t_ns[-1]) + 10**10) if reference == "disjoint" else None
    out = plot_trajectory(tmp_path / "t.png", est, gt)
    assert png_size(out) == (1200, 500) and out.stat().st_size > 10_000


def test_error_plot_with_bounds(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 30.0, 600)
    sigmas = np.tile([0.1, 0.1, 0.2, 0.01, 0.01, 0.05], (600, 1))
    errors = rng.normal(size=(600, 6)) * sigmas
    out = plot_errors_with_bounds(tmp_path / "errors.png", t, errors, sigmas,
                                  labels=["x [m]", "y [m]", "z [m]", "roll [rad]",
                                          "pitch [rad]", "yaw [rad]"])
    width, height = png_size(out)
    assert width == 1200 and height > 500 and out.stat().st_size > 20_000

    with pytest.raises(ValueError):
        plot_errors_with_bounds(tmp_path / "bad.png", t, errors, sigmas[:, :3])
    with pytest.raises(ValueError):
        plot_errors_with_bounds(tmp_path / "bad.png", t, errors, sigmas, labels=["x"])


def test_plots_need_no_display_and_leave_pyplot_alone(tmp_path: Path) -> None:
    """A GUI backend requested via the environment must not matter: pyplot is never used."""
    script = textwrap.dedent(f"""
        import sys
        import numpy as np
        from vio_backend.eval.plots import plot_errors_with_bounds
        t = np.linspace(0.0, 1.0, 50)
        plot_errors_with_bounds({str(tmp_path / "e.png")!r}, t, np.zeros((50, 2)),
                                np.ones((50, 2)), labels=["a", "b"])
        assert "matplotlib.pyplot" not in sys.modules
    """)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["MPLBACKEND"] = "TkAgg"
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert png_size(tmp_path / "e.png")[0] > 0
