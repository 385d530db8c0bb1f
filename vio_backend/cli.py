"""``vio-backend``: the command line (no ROS needed).

    vio-backend replay BAG [--config FILE] [--backend isam2|fixed_lag] [--out DIR]
    vio-backend simulate OUT (--euroc FOLDER | --synthetic) [...]

Unusable input ends with a one-line reason on stderr and a non-zero exit code:
2 when nothing could be done (missing or unreadable bag, bad configuration), 1 when a
replay stopped part-way (its outputs so far are written). When the reader of the standard
output goes away (``| head``), the command ends quietly with 141, as a shell reports a
process ended by SIGPIPE.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

EXIT_PARTIAL = 1
EXIT_UNUSABLE = 2
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE


def _replay(args: argparse.Namespace) -> int:
    from .core.config import ConfigError, load_config
    from .io.bag import BagError
    from .replay import run_replay, summary_text

    overrides = {}
    if args.backend is not None:
        overrides["backend"] = args.backend
    if args.max_features is not None:
        overrides["tracks.max_features"] = args.max_features
    try:
        cfg = load_config(args.config, overrides)
    except ConfigError as exc:
        print(f"vio-backend: {exc}", file=sys.stderr)
        return EXIT_UNUSABLE
    out = Path(args.out) if args.out else Path("out") / Path(args.bag).name
    stream = None if args.quiet or not sys.stderr.isatty() and not args.progress else sys.stderr
    try:
        result = run_replay(args.bag, out, cfg, groundtruth=args.groundtruth, stream=stream,
                            warn=lambda text: print(f"warning: {text}", file=sys.stderr))
    except BagError as exc:
        print(f"vio-backend: {exc}", file=sys.stderr)
        return EXIT_UNUSABLE
    except (OSError, ValueError) as exc:  # e.g. an unreadable --groundtruth file
        print(f"vio-backend: {exc}", file=sys.stderr)
        return EXIT_UNUSABLE
    print(summary_text(result))
    print(f"outputs in {out}/")
    if result.error is not None:
        print(f"vio-backend: stopped early: {result.error}", file=sys.stderr)
        return EXIT_PARTIAL
    return 0


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vio_backend")
    except PackageNotFoundError:  # a source tree run without installing it
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vio-backend", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    replay = sub.add_parser("replay", help="run the estimator over a bag, write outputs")
    replay.add_argument("bag", help="rosbag2 directory (mcap or sqlite3) or ROS 1 .bag")
    replay.add_argument("--config", help="ROS 2 parameter file (default: config/euroc.yaml)")
    replay.add_argument("--backend", choices=("isam2", "fixed_lag"), help="override 'backend'")
    replay.add_argument("--out", help="output directory (default: out/<bag name>)")
    replay.add_argument("--groundtruth", help="TUM or EuRoC CSV file (default: the bag's "
                        "/groundtruth topic)")
    replay.add_argument("--max-features", type=int, help="override 'tracks.max_features'")
    replay.add_argument("--quiet", action="store_true", help="no progress bar")
    replay.add_argument("--progress", action="store_true",
                        help="progress bar even when stderr is not a terminal")
    replay.set_defaults(func=_replay)

    from .sim import command as simulate

    sim = sub.add_parser("simulate", help="write EuRoC-style bags (DESIGN section 4)")
    simulate.add_arguments(sim)
    sim.set_defaults(func=simulate.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code = args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
    except BrokenPipeError:
        # nothing more can reach the reader; stdout goes to devnull so that the flush at
        # exit does not raise again (the recipe of Python's signal module documentation)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    return code


if __name__ == "__main__":
    sys.exit(main())
