"""Replay speed of two revisions of this repository, side by side in one run.

    python benchmarks/compare_revisions.py BEFORE [AFTER] [--runs 3] [--backend fixed_lag]
                                           [--bag BAG] [--json out.json]

Each revision (any git revision; AFTER defaults to the working tree) is checked out into a
temporary worktree and its own ``benchmarks/replay_speed.py`` runs there, in its own
process, with that tree first on the import path. The two alternate (before, after,
before, after, ...) so a change in the machine's speed hits both alike; the figures are
the medians over the runs and the paired ratios after / before. Say how loaded the
machine was when quoting them.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

REPO = Path(__file__).resolve().parents[1]
FIGURES = ("realtime_factor", "p50_ms", "p99_ms", "max_ms", "wall_s", "read_s", "ate_rmse_m",
           "keyframes")


@contextmanager
def checkout(revision: str | None) -> Iterator[Path]:
    """A worktree of ``revision`` (None: this working tree as it is)."""
    if revision is None:
        yield REPO
        return
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-q", str(tree),
                        revision], check=True)
        try:
            yield tree
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)],
                           check=True)


def one_run(tree: Path, bag: str, backend: str) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".json") as out:
        env = dict(os.environ, PYTHONPATH=str(tree))
        subprocess.run([sys.executable, str(tree / "benchmarks" / "replay_speed.py"), bag,
                        "--runs", "1", "--backend", backend, "--json", out.name],
                       check=True, env=env, cwd=tree, stderr=subprocess.DEVNULL)
        return json.loads(Path(out.name).read_text())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before")
    parser.add_argument("after", nargs="?")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--backend", default="fixed_lag")
    parser.add_argument("--bag", default=str(REPO / "bags" / "mh01_features"))
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    bag = str(Path(args.bag).resolve())
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    with checkout(args.before) as before, checkout(args.after) as after:
        for i in range(args.runs):
            for name, tree in (("before", before), ("after", after)):
                runs[name].append(one_run(tree, bag, args.backend))
                r = runs[name][-1]
                print(f"run {i + 1} {name}: {r['realtime_factor']:.2f}x real time, p50 "
                      f"{r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms, ATE "
                      f"{r['ate_rmse_m']:.4f} m", file=sys.stderr, flush=True)
    summary: dict = {"before": args.before, "after": args.after or "working tree",
                     "backend": args.backend, "bag": bag, "runs": args.runs}
    print(f"| {args.backend} | before ({args.before}) | after ({summary['after']}) | "
          "after / before (paired median) |")
    print("|---|---|---|---|")
    for key in [k for k in FIGURES if all(k in r for r in runs["before"] + runs["after"])]:
        b = statistics.median(r[key] for r in runs["before"])
        a = statistics.median(r[key] for r in runs["after"])
        ratio = statistics.median(ra[key] / rb[key]
                                  for ra, rb in zip(runs["after"], runs["before"]))
        summary[key] = {"before": b, "after": a, "ratio": ratio}
        print(f"| {key} | {b:.4g} | {a:.4g} | {ratio:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
