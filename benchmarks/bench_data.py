"""Benchmark: generate the full dataset (5 rigs x 960 clips x 300 frames) from scratch.

    python benchmarks/bench_data.py [--clips 960] [--workers 2]

Writes into a temporary folder (nothing is reused) and prints per-rig and total frames/s and the
speed-up over real time (60 fps). Target: all five rigs in <= 5 minutes on 2 cores (>= 100x).
"""
import argparse
import sys
import tempfile
import time

from onerig.cli import build_parser


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", type=int, default=960)
    p.add_argument("--workers", type=int, default=0)
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        args = build_parser().parse_args(["data", "--all", "--clips", str(a.clips), "--out", tmp, "--no-report", "--force",
                                          "--workers", str(a.workers)])
        t0 = time.time()
        rc = args.func(args)
        secs = time.time() - t0
    frames = 5 * a.clips * 300
    print(f"benchmark: {frames} frames in {secs:.1f} s = {frames / secs:.0f} frames/s, "
          f"{frames / 60 / secs:.0f}x real time, target <= 300 s: {'met' if secs <= 300 else 'NOT met'}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
