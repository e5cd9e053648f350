"""Run every benchmark in one process and print the results as Markdown (see BENCHMARKS.md).

Usage: ``python benchmarks/run.py [--skip-build] [--only SECTION ...] [--json FILE]``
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

import bench_build  # noqa: E402
import bench_closed_loop  # noqa: E402
import bench_dynamics  # noqa: E402
import bench_kernels  # noqa: E402
import bench_real_arms  # noqa: E402
import bench_study  # noqa: E402
import bench_tuning  # noqa: E402

SECTIONS = ("dynamics", "closed_loop", "tuning", "real_arms", "build", "kernels", "study")
TITLES = {"dynamics": "Compiled dynamics", "closed_loop": "Closed loop", "tuning": "Tuning", "real_arms": "Real-arm scale",
          "build": "Kernel build time", "kernels": "The staged kernel", "study": "Studies on Dask"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--skip-build", action="store_true", help="skip timing the one-time C++ build")
    parser.add_argument("--only", nargs="+", choices=SECTIONS, default=SECTIONS, metavar="SECTION",
                        help=f"run only these sections ({', '.join(SECTIONS)}; tuning needs closed_loop)")
    parser.add_argument("--json", metavar="FILE", help="also write the raw results as JSON")
    args = parser.parse_args()
    modules = {"dynamics": bench_dynamics, "closed_loop": bench_closed_loop, "tuning": bench_tuning,
               "real_arms": bench_real_arms, "build": bench_build, "kernels": bench_kernels, "study": bench_study}
    if "tuning" in args.only and "closed_loop" not in args.only:
        parser.error("tuning compares with the closed loop's Pinocchio figure: add closed_loop")
    results = {}
    for name in SECTIONS:
        if name not in args.only:
            continue
        # Each section is printed (and the JSON rewritten) as it finishes: a later section that
        # fails loses nothing measured before it.
        if name == "dynamics":
            results[name] = bench_dynamics.run(skip_build=args.skip_build)
        elif name == "tuning":
            results[name] = bench_tuning.run(results["closed_loop"]["pinocchio_python_rk4"])
        else:
            results[name] = modules[name].run()
        print(f"## {TITLES[name]}\n")
        print(modules[name].markdown(results[name]))
        print(flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2, default=float))
    if "dynamics" not in results:  # whose section names the machine
        m = bench_dynamics.machine()
        print(f"Machine: {m['cpu']}, {m['cores']} cores; Python {m['python']}, numpy {m['numpy']}, "
              f"casadi {m['casadi']}, Pinocchio {m['pinocchio']}, {m['cc']}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
