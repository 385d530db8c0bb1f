"""How much does the ATE move when the input barely changes?

    python benchmarks/sensitivity.py [--seeds 10] [--fault imu-nan:start=22] [--json out.json]

The fault matrix bounds near-clean faults (a few NaN IMU samples, malformed messages) at
1.3x the clean run's ATE. This measures the spread that bound has to live with: the same
40 s cut of the bundled bag as the matrix, with the same near-clean fault placed at
random by each seed, replayed once per seed, against the clean cut replayed in the same
run. The estimator takes discrete decisions (gates, track admission, relinearization),
so tiny input changes can move it onto a different path.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from vio_backend import cli

BUNDLED = Path(__file__).resolve().parents[1] / "bags" / "mh01_features"
CUT = ("--from-bag", str(BUNDLED), "--start-offset", "12", "--duration", "40")


def _quiet(argv: list[str]) -> int:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return cli.main(argv)


def replay_ate(root: Path, name: str, simulate: list[str]) -> float:
    bag, out = root / name, root / f"{name}-out"
    if _quiet(["simulate", str(bag), *CUT, *simulate]) != 0:
        raise SystemExit(f"simulate failed for {name}")
    if _quiet(["replay", str(bag), "--out", str(out), "--quiet"]) != 0:
        raise SystemExit(f"replay failed for {name}")
    return float(json.loads((out / "metrics.json").read_text())["ate_rmse_m"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--fault", default="imu-nan:start=22")
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        clean = replay_ate(root, "clean", ["--seed", "1"])
        ates = []
        for seed in range(1, args.seeds + 1):
            ates.append(replay_ate(root, f"seed{seed}", ["--seed", str(seed),
                                                         "--fault", args.fault]))
            print(f"seed {seed}: ATE {ates[-1]:.4f} m, {ates[-1] / clean:.2f}x clean",
                  file=sys.stderr, flush=True)
    ratios = np.asarray(ates) / clean
    print(f"{args.fault} on the bundled cut, {args.seeds} seeds; clean ATE {clean:.4f} m")
    print(f"ratio to clean: min {ratios.min():.2f}, median {np.median(ratios):.2f}, "
          f"max {ratios.max():.2f}; above 1.3x: {int(np.sum(ratios > 1.3))} of {len(ratios)}")
    if args.json:
        Path(args.json).write_text(json.dumps({"fault": args.fault, "clean_ate_m": clean,
                                               "ates_m": ates, "ratios": ratios.tolist()},
                                              indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
