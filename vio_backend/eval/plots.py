"""PNG plots of a trajectory against ground truth and of errors against their 3σ bounds.

Figures are built with ``matplotlib.figure.Figure`` on an explicit Agg canvas and never
through pyplot, so plotting needs no display and leaves the process-wide backend alone
(the rclpy node or a user's notebook may have chosen another one).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vio_backend.eval.metrics import Alignment, ate

DEFAULT_ERROR_LABELS = ("x [m]", "y [m]", "z [m]", "roll [rad]", "pitch [rad]", "yaw [rad]")


def _save(fig: Figure, path_png: str | Path) -> Path:
    """Render on an Agg canvas and write the PNG, creating the folder if needed."""
    path = Path(path_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, format="png", dpi=100)
    return path


def _positions_and_stamps(traj: Any) -> tuple[np.ndarray, np.ndarray]:
    return (np.asarray(traj.positions, dtype=float).reshape(-1, 3),
            np.asarray(traj.t_ns, dtype=np.int64).reshape(-1))


def plot_trajectory(path_png: str | Path, estimate: Any, reference: Any | None = None,
                    title: str = "", align: Alignment = "se3",
                    max_diff_s: float = 0.01) -> Path:
    """Top view (x-y) and height over time of the estimate, with ground truth if given.

    The plot stays in the estimate's odom frame (what RViz shows); the ground truth is
    moved into it with the inverse of the ATE alignment. When too few poses match for an
    alignment the ground truth is drawn as recorded and labelled so: a plot of a failed
    run is still worth writing.
    """
    est_p, est_t = _positions_and_stamps(estimate)
    ref_p, ref_t = (_positions_and_stamps(reference) if reference is not None
                    else (np.empty((0, 3)), np.empty(0, dtype=np.int64)))
    starts = [t[0] for t in (est_t, ref_t) if len(t)]
    t0 = int(min(starts)) if starts else 0

    ref_label = "ground truth"
    subtitle = ""
    if len(ref_p) and len(est_p):
        try:
            res = ate(estimate, reference, max_diff_s=max_diff_s, align=align)
        except ValueError:
            ref_label = "ground truth (not aligned)"
        else:
            ref_p = (ref_p - res.translation) @ res.rotation  # Rᵀ(p − t), row-wise
            ref_label = f"ground truth ({align}-aligned)"
            subtitle = f"ATE RMSE {res.rmse_m:.3f} m over {res.num_matched} poses"

    fig = Figure(figsize=(12.0, 5.0), layout="constrained")
    top, height = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.0, 1.4]})
    if len(ref_p):
        top.plot(ref_p[:, 0], ref_p[:, 1], color="0.45", lw=1.2, label=ref_label)
        height.plot((ref_t - t0) / 1e9, ref_p[:, 2], color="0.45", lw=1.2, label=ref_label)
    if len(est_p):
        top.plot(est_p[:, 0], est_p[:, 1], color="tab:blue", lw=1.2, label="estimate")
        top.plot(est_p[0, 0], est_p[0, 1], "o", color="tab:green", label="start")
        height.plot((est_t - t0) / 1e9, est_p[:, 2], color="tab:blue", lw=1.2,
                    label="estimate")
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    top.set_title("top view")
    height.set_xlabel("time since start [s]")
    height.set_ylabel("z [m]")
    height.set_title("height")
    for ax in (top, height):
        ax.grid(True, alpha=0.3)
        if ax.lines:
            ax.legend(loc="best", fontsize="small")
    heading = " — ".join(s for s in (title, subtitle) if s)
    if heading:
        fig.suptitle(heading)
    return _save(fig, path_png)


def plot_errors_with_bounds(path_png: str | Path, t_s: np.ndarray, errors: np.ndarray,
                            sigmas: np.ndarray,
                            labels: Sequence[str] = DEFAULT_ERROR_LABELS,
                            title: str = "") -> Path:
    """Each error component against ±3σ of the estimator's own covariance.

    A consistent estimator keeps about 99.7 % of the samples inside the band; the share
    inside is printed on each panel so over- and under-confidence are read at a glance.
    Panels fill two columns top to bottom, so 6-DoF pose errors show position on the left
    and orientation on the right.
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    e = np.asarray(errors, dtype=float)
    s = np.asarray(sigmas, dtype=float)
    if e.ndim != 2 or s.shape != e.shape or len(t) != len(e):
        raise ValueError(f"need t_s (N,), errors (N, k) and sigmas (N, k); got {t.shape}, "
                         f"{e.shape}, {s.shape}")
    k = e.shape[1]
    if len(labels) != k:
        raise ValueError(f"{len(labels)} labels for {k} error components")
    ncols = 2 if k > 1 else 1
    nrows = -(-k // ncols)
    fig = Figure(figsize=(6.0 * ncols, 2.2 * nrows + 0.6), layout="constrained")
    axes = fig.subplots(nrows, ncols, sharex=True, squeeze=False)
    for i in range(k):
        ax = axes[i % nrows, i // nrows]
        bound = 3.0 * s[:, i]
        ax.fill_between(t, -bound, bound, color="tab:orange", alpha=0.25, lw=0,
                        label="±3σ")
        ax.plot(t, e[:, i], color="tab:blue", lw=1.0, label="error")
        inside = float(np.mean(np.abs(e[:, i]) <= bound)) if len(t) else float("nan")
        ax.set_title(f"{labels[i]}: {inside:.1%} within 3σ", fontsize="medium")
        ax.set_ylabel(labels[i])
        ax.grid(True, alpha=0.3)
    for j in range(k, nrows * ncols):
        axes[j % nrows, j // nrows].set_visible(False)
    for col in range(ncols):
        last = min(k - 1, (col + 1) * nrows - 1)
        ax = axes[last % nrows, col]
        ax.set_xlabel("time [s]")
        ax.xaxis.set_tick_params(labelbottom=True)
    axes[0, 0].legend(loc="upper right", fontsize="small")
    if title:
        fig.suptitle(title)
    return _save(fig, path_png)
