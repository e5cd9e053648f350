"""Studies in chunks: this process's OpenMP against a Dask LocalCluster (see BENCHMARKS.md).

Three measurements, one run:

- throughput: a 10^6-design Monte Carlo of model error (2 s at 1 ms, 2,000 steps a design),
  written to Parquet, on this process's OpenMP threads (all cores) and on a ``LocalCluster``
  of as many single-threaded worker processes; the client and the scheduler share those
  cores with the workers;
- the client's peak memory for 10^7 designs (0.01 s horizon), polled in the client process of
  ``oscarm montecarlo --workers N`` (client and scheduler; the workers are separate
  processes, measured too);
- the client's writing: parts of 10,000 rows written one after another (every part of a study
  goes through the one client, so this rate bounds a study on a large cluster);
- the per-chunk overhead: 400 chunks of 10 designs at 0.01 s, whose computing is negligible,
  locally and on the cluster, less a run of one chunk (the fixed cost: on Dask the cluster's
  start): the wall time per chunk is the overhead of a chunk (the batch call, writing its part;
  on Dask also scheduling it and moving its arguments and rows).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _throughput(samples: int, workers: int) -> dict:
    from oscarm.experiment import Experiment
    from oscarm.simulation import Simulator
    from oscarm.tuning.study import montecarlo

    sim = Simulator(Experiment(horizon=2.0))
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, options in (("local", {}), ("dask", {"workers": workers})):
            started = time.perf_counter()
            result = montecarlo(samples, 0.1, 2026, simulator=sim, out=Path(tmp) / label, **options)
            out[label] = {"s": time.perf_counter() - started, "designs": result.designs, "diverged": result.diverged}
    return out


def _overhead(workers: int, chunks: int = 400, chunk: int = 10) -> dict:
    from oscarm.experiment import Experiment
    from oscarm.simulation import Simulator
    from oscarm.tuning.study import montecarlo

    sim = Simulator(Experiment(horizon=0.01))
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, options in (("local", {}), ("dask", {"workers": workers})):
            seconds = {}
            for n in (1, chunks):  # one chunk: the fixed cost of a run (on Dask: the cluster's start)
                started = time.perf_counter()
                montecarlo(n * chunk, 0.1, 1, simulator=sim, out=Path(tmp) / f"{label}-{n}", chunk=chunk, **options)
                seconds[n] = time.perf_counter() - started
            out[label] = (seconds[chunks] - seconds[1]) / (chunks - 1)
            out[f"{label}_start_s"] = seconds[1]
    return out


def _client_memory(samples: int, workers: int) -> dict:
    import psutil

    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "oscarm", "montecarlo", "--samples", str(samples), "--spread", "0.1", "--seed", "1",
               "--horizon", "0.01", "--workers", str(workers), "--out", str(Path(tmp) / "study"), "--quiet"]
        started = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        client, peak, worker_peak = psutil.Process(proc.pid), 0, 0
        while proc.poll() is None:
            try:
                peak = max(peak, client.memory_info().rss)
                for child in client.children(recursive=True):
                    worker_peak = max(worker_peak, child.memory_info().rss)
            except psutil.Error:
                pass
            time.sleep(0.2)
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr.read().decode())
        parts = len(list((Path(tmp) / "study").glob("part-*.parquet")))
        size = sum(p.stat().st_size for p in (Path(tmp) / "study").glob("part-*.parquet"))
    return {"samples": samples, "s": time.perf_counter() - started, "client_peak_bytes": peak,
            "worker_peak_bytes": worker_peak, "parts": parts, "bytes_on_disk": size}


def _write_rate(rows: int = 10000, parts: int = 20) -> dict:
    """The client's rate of writing parts of ``rows`` rows (the bound of a study on a large
    cluster: every part goes through this one writer)."""
    from oscarm.experiment import Experiment, Gains
    from oscarm.simulation import Simulator
    from oscarm.tuning.study import UNCERTAIN_KINDS, MonteCarloPlan, _write_part, column_units, run_chunk

    sim = Simulator(Experiment(horizon=0.01))
    scaled = tuple(n for n in sim.parameter_names if sim.parameter_kinds[n] in UNCERTAIN_KINDS)
    columns = run_chunk(MonteCarloPlan(rows, 0.1, 1, Gains.default(len(sim.task_axes)), scaled), sim, 0, rows)
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        for i in range(parts):
            _write_part(Path(tmp), i * rows, columns, {"units": column_units(sim.loop, scaled)})
        seconds = (time.perf_counter() - started) / parts
        size = (Path(tmp) / "part-000000000000.parquet").stat().st_size
    return {"rows": rows, "s": seconds, "bytes": size}


def _draws_us() -> float:
    import timeit

    import numpy as np

    n = 20000
    return min(timeit.repeat(lambda: [np.random.default_rng([5, i]).uniform(0.9, 1.1, 7) for i in range(n)],
                             number=1, repeat=3)) / n * 1e6


def run() -> dict:
    workers = os.cpu_count() or 1
    return {"workers": workers, "throughput": _throughput(1_000_000, workers), "overhead": _overhead(workers),
            "memory": _client_memory(10_000_000, workers), "draw_us": _draws_us(), "write": _write_rate()}


def markdown(r: dict) -> str:
    t, o, m, n, w = r["throughput"], r["overhead"], r["memory"], r["workers"], r["write"]
    designs = t["local"]["designs"]
    return "\n".join([
        f"| task | this process, OpenMP on {n} threads | LocalCluster of {n} single-threaded workers | ratio |",
        "|---|---:|---:|---:|",
        f"| Monte Carlo, {designs:,} designs x 2,000 steps, to Parquet | {t['local']['s']:.1f} s "
        f"({designs / t['local']['s']:,.0f} designs/s) | {t['dask']['s']:.1f} s ({designs / t['dask']['s']:,.0f} designs/s) "
        f"| {t['local']['s'] / t['dask']['s'] * 100:.0f} % of the local throughput |",
        f"| wall time per chunk of 10 designs x 10 steps (the overhead of a chunk) | {o['local'] * 1e3:.1f} ms | "
        f"{o['dask'] * 1e3:.1f} ms | Dask adds {(o['dask'] - o['local']) * 1e3:.1f} ms a chunk |",
        "",
        f"`oscarm montecarlo --samples {m['samples']:,} --horizon 0.01 --workers {n}`: {m['s']:.0f} s, "
        f"{m['parts']:,} parts ({m['bytes_on_disk'] / 1e6:.0f} MB on disk); peak resident memory of the client "
        f"process (client and scheduler) {m['client_peak_bytes'] / 2**20:.0f} MiB, of a worker "
        f"{m['worker_peak_bytes'] / 2**20:.0f} MiB. Drawing one design's factors "
        f"(`numpy.random.default_rng([seed, i])`, 7 factors) costs {r['draw_us']:.0f} us. The client writes a part "
        f"of {w['rows']:,} rows in {w['s'] * 1e3:.1f} ms ({w['rows'] / w['s']:,.0f} rows/s, "
        f"{w['bytes'] / w['s'] / 1e6:.0f} MB/s, "
        f"{w['bytes'] / w['rows']:.0f} B a row).",
    ])


if __name__ == "__main__":
    import json

    result = run()
    print(markdown(result))
    print(json.dumps(result, indent=2))
