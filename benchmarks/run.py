"""Run every benchmark in one process and print the results as Markdown (see BENCHMARKS.md).

Usage: ``python benchmarks/run.py [--skip-build] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

# As the command line does (oscarm.cli): threads left spinning by the peers' numpy calls
# (OpenBLAS) or by a 1-thread run (OpenMP) would take cores from the timed batches.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "passive")

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_closed_loop  # noqa: E402
import bench_dynamics  # noqa: E402
import bench_tuning  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--skip-build", action="store_true", help="skip timing the one-time C++ build")
    parser.add_argument("--json", metavar="FILE", help="also write the raw results as JSON")
    args = parser.parse_args()
    results = {"dynamics": bench_dynamics.run(skip_build=args.skip_build), "closed_loop": bench_closed_loop.run()}
    results["tuning"] = bench_tuning.run(results["closed_loop"]["pinocchio_python_rk4"])
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    print("## Compiled dynamics\n")
    print(bench_dynamics.markdown(results["dynamics"]))
    print("\n## Closed loop\n")
    print(bench_closed_loop.markdown(results["closed_loop"]))
    print("\n## Tuning\n")
    print(bench_tuning.markdown(results["tuning"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
