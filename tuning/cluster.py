"""A study's chunks on Dask distributed: a ``LocalCluster`` here, or the workers of a running scheduler.

The client sends each worker the kernel's *sources*, not a path: one
:class:`~oscarm.runtime.build.KernelSource` (the C, the function table and the sealed
manifest, a few hundred kB) per study, broadcast to every worker with
``client.scatter(..., broadcast=True)``. A worker checks, once per process, that it runs the
client's oscarm and has a C compiler (one line naming the worker otherwise), verifies the
source's ``source_hash`` (once per kernel source and process), and builds the library into its own cache
(:func:`oscarm.runtime.build.build_source`: ``<model>-loop-<source_hash>-<build key id>``, under
its own lock), or uses a build it already has. No shared filesystem is needed, nor CasADi or
Pinocchio on a worker: only oscarm's runtime, numpy and a C compiler.

Rows are the same wherever a chunk runs: design ``i`` depends on ``i`` alone
(:mod:`oscarm.tuning.study`), and a worker whose build key equals the client's runs the same
machine code. A worker built for another target (another ``-march``, no FMA) agrees to
rounding, not bit for bit (README, "Studies bigger than one machine").

At most two chunks per worker thread are in flight: the client holds a bounded number of
results whatever the study's size, and only the client writes them.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import tempfile
import threading
import time
import warnings
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from oscarm.checks import read_bytes
from oscarm.errors import FileProblem, InvalidValue, OscarmError, OscarmWarning, warn

#: A Dask scheduler's address as --scheduler takes it.
SCHEDULER_ADDRESS = re.compile(r"tcp://(?P<host>[A-Za-z0-9_.\-]+|\[[0-9A-Fa-f:]+\]):(?P<port>[0-9]{1,5})\Z")
#: Chunks in flight per worker thread: one running, one queued behind it.
IN_FLIGHT_PER_THREAD = 2
#: Seconds between two readings of the cluster's thread count.
THREADS_REFRESH_S = 2.0


def check_scheduler(address: object) -> str:
    """``address`` if it is ``tcp://HOST:PORT`` (a port 1..65535), else one line."""
    match = SCHEDULER_ADDRESS.match(address) if isinstance(address, str) else None
    if not match or not 1 <= int(match["port"]) <= 65535:
        raise InvalidValue(f"a Dask scheduler address is tcp://HOST:PORT (got {address!r})")
    return address


@contextmanager
def dask_client(workers: int | None, scheduler: str | None, timeout: float) -> Iterator:
    """A ``distributed.Client`` of a new ``LocalCluster`` of ``workers`` single-threaded
    processes, or of the running scheduler at ``scheduler`` (reached within ``timeout`` s, or
    one line)."""
    import logging

    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler is None:
        # The workers' own log lines ("Compute Failed" and a traceback) would print beside the one
        # line the client reports for a chunk that raises.
        try:
            with _workers_ignore_interrupts():
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                                       silence_logs=logging.CRITICAL)
        except RuntimeError as exc:  # "Nanny failed to start": a worker process died while starting
            raise OscarmError(f"the Dask LocalCluster's worker processes did not start ({exc}); their own errors are "
                              "printed above (a script that starts its study at module level needs "
                              "`if __name__ == \"__main__\":`)") from None
        with cluster, Client(cluster) as client:
            yield client
        return
    try:
        client = Client(scheduler, timeout=f"{timeout}s")
    except (OSError, TimeoutError) as exc:
        raise FileProblem(f"cannot reach the Dask scheduler at {scheduler} within {timeout:g} s "
                          f"({type(exc).__name__})") from None
    with client:
        yield client


def check_not_a_child_process(what: str) -> None:
    """Refuse, in one line, a LocalCluster started from a child process: above all a script run
    again by the cluster's own worker processes, which import the main module (Python's spawn)
    and so start the study again unless it sits under ``if __name__ == "__main__":``."""
    import multiprocessing

    # While a spawned child runs the script again, parent_process() is not set yet, but its
    # process name is (spawn's prepare sets it first): not the parent's "MainProcess".
    if multiprocessing.parent_process() is not None or multiprocessing.current_process().name != "MainProcess":
        raise InvalidValue(f"{what} starts a Dask LocalCluster, but this is a child process: a script whose study runs "
                           "on workers must start it under `if __name__ == \"__main__\":` (the workers import the "
                           "script again)")


@contextmanager
def _workers_ignore_interrupts() -> Iterator[None]:
    """SIGINT ignored while the LocalCluster's worker processes start, so that they inherit it
    ignored (Python installs no KeyboardInterrupt handler then): Ctrl-C reaches the client alone,
    which stops the study and closes the cluster, instead of every worker printing a traceback."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


#: Each worker process's loaded kernels, by source_hash (a kernel is built and loaded once per process).
_WORKER_KERNELS: dict = {}
#: The files clients sent to this worker process, by SHA-256 of their content.
_WORKER_FILES: dict = {}
_WORKER_FILES_LOCK = threading.Lock()
_SCRATCH: tempfile.TemporaryDirectory | None = None


def _worker_name() -> str:
    from distributed import get_worker

    try:
        return f"worker {get_worker().address}"
    except ValueError:
        return "this process"


def worker_kernel(source):
    """The :class:`~oscarm.runtime.simulation.ClosedLoop` of a kernel source in this worker process:
    the oscarm version and the compiler checked, the source verified, built here if this
    process's cache has no build of it for this CPU, loaded once."""
    from oscarm.runtime.build import build_source
    from oscarm.runtime.simulation import load_closed_loop

    loop = _WORKER_KERNELS.get(getattr(source, "source_hash", None))
    if loop is None:
        try:
            loop = load_closed_loop(build_source(source).folder)  # checks the source, then the compiler
        except OscarmError as exc:
            raise OscarmError(f"{_worker_name()}: {exc}") from None
        _WORKER_KERNELS[source.source_hash] = loop
    return loop


def worker_threads() -> int:
    """Threads for one chunk's batch in this worker: its thread count shared by the chunks it runs
    now (1 outside a worker); never ``os.cpu_count()``, which counts cores other workers use."""
    from distributed import get_worker

    try:
        state = get_worker().state
    except ValueError:
        return 1
    return max(1, state.nthreads // max(1, len(state.executing)))


def _scratch_folder() -> Path:
    """The Dask worker's local directory, which Dask removes with the worker (and purges after
    a killed one); outside a worker, a temporary folder removed when this process exits."""
    global _SCRATCH
    from distributed import get_worker

    try:
        return Path(get_worker().local_directory)
    except ValueError:
        if _SCRATCH is None:
            _SCRATCH = tempfile.TemporaryDirectory(prefix="oscarm-files-")
        return Path(_SCRATCH.name)


def worker_file(name: str, data: bytes) -> Path:
    """A file the client sent (a CSV excitation), written once per content into the worker's
    scratch folder: a worker needs no copy of the client's files nor a shared filesystem, and
    leaves no file behind once it closes."""
    digest = hashlib.sha256(data).hexdigest()
    with _WORKER_FILES_LOCK:  # a worker of several threads runs several chunks at once
        path = _WORKER_FILES.get(digest)
        if path is None or not path.is_file():
            folder = _scratch_folder() / "oscarm-files" / digest[:16]
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / Path(name).name
            fd, partial = tempfile.mkstemp(dir=folder, prefix=".partial-")
            with os.fdopen(fd, "wb") as out:
                out.write(data)
            os.replace(partial, path)
            _WORKER_FILES[digest] = path
    return path


def _worker_chunk(run_chunk: Callable, source, experiment, p_plant, plan, start: int, stop: int,
                  data_file: tuple[str, bytes] | None = None) -> tuple[dict, list[str]]:
    """A chunk's columns, and the texts of the OscarmWarnings its runs gave (a divergence hint),
    for the client to say: a worker's own stderr is not the user's (nor is it --quiet)."""
    loop = worker_kernel(source)
    if data_file is not None:
        experiment = replace(experiment, disturbance_file=str(worker_file(*data_file)))
    # Python's warning state is per process: a worker running chunks on several threads may
    # file one chunk's hint under another's, which changes who says it, not what the rows hold.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", OscarmWarning)
        columns = run_chunk(plan, loop.bind(experiment, p_plant), start, stop, nthreads=worker_threads())
    return columns, list(dict.fromkeys(str(w.message) for w in caught if issubclass(w.category, OscarmWarning)))


def chunks_on_dask(run_chunk: Callable, plan, simulator, todo: list[int], chunk: int, workers: int | None,
                   scheduler: str | None = None, timeout: float = 10.0) -> Iterator[tuple[int, dict]]:
    """``(start, columns)`` of every chunk of ``todo``, as the chunks finish, computed on Dask.

    Parameters
    ----------
    run_chunk : callable
        :func:`oscarm.tuning.study.run_chunk` (what a worker runs on each chunk).
    plan : GridPlan or MonteCarloPlan
    simulator : BoundLoop
        The client's kernel, experiment and plant: its folder's sources go to the workers.
    todo : list of int
        The first design of each chunk to run.
    chunk : int
        Designs per chunk.
    workers : int or None
        Worker processes of a new ``LocalCluster`` (one thread each); None with ``scheduler``.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running scheduler.
    timeout : float
        Seconds to reach it.

    Raises
    ------
    OscarmError
        If a chunk raises on a worker: its design range and the error, in one line. A chunk
        whose worker dies is run again by Dask on another worker (up to Dask's
        ``allowed-failures``), not reported.
    """
    from distributed import as_completed

    from oscarm.runtime.build import pack_source

    source = pack_source(simulator.loop.folder)
    experiment, p_plant = simulator.experiment, np.asarray(simulator.p_plant)
    # A CSV excitation travels with the chunks, as the kernel's sources do (workers may not see
    # the client's files): its bytes, read once here, checked when a worker reads them.
    data_file = None
    if experiment.disturbance_file:
        data_file = (Path(experiment.disturbance_file).name, read_bytes(experiment.disturbance_file, "excitation file"))
    with dask_client(workers, scheduler, timeout) as client:
        shared = client.scatter(source, broadcast=True)
        # (A list of one: scattering the tuple itself would scatter its items one by one.)
        shared_file = client.scatter([data_file], broadcast=True)[0] if data_file is not None else None
        pending, first_design = iter(todo), {}
        running = as_completed()
        threads = {"count": 1, "read": -math.inf}

        def capacity() -> int:
            # The cluster's thread count, re-read every few seconds (not per chunk: a round trip
            # to the scheduler), so that a cluster that grows gets more chunks in flight.
            now = time.monotonic()
            if now - threads["read"] > THREADS_REFRESH_S:
                threads["count"] = max(1, int(client.scheduler_info(n_workers=0).get("total_threads", 1)))
                threads["read"] = now
            return IN_FLIGHT_PER_THREAD * threads["count"]

        def fill():
            while len(first_design) < capacity():
                start = next(pending, None)
                if start is None:
                    return
                future = client.submit(_worker_chunk, run_chunk, shared, experiment, p_plant, plan, start,
                                       min(start + chunk, plan.designs), shared_file, pure=False)
                first_design[future.key] = start
                running.add(future)

        fill()
        with _interrupts_kept() as interrupted:
            yield from _completed(running, first_design, interrupted, fill, plan, chunk)


@contextmanager
def _interrupts_kept() -> Iterator[threading.Event]:
    """An Event set by every SIGINT while the study's chunks are awaited. The handler raises
    KeyboardInterrupt as Python's does, but Python drops one raised inside a garbage-collector
    callback (distributed's GC diagnosis runs one: "Exception ignored in ..."), and the study then
    ran to its end; the Event lets the loop raise it at the next chunk instead."""
    import signal
    import sys

    interrupted = threading.Event()
    # Only over Python's own handler: a caller's handler, or SIGINT ignored, stays as it is.
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield interrupted
        return

    def handler(signum, frame):
        interrupted.set()
        raise KeyboardInterrupt

    def unraisable(info):  # what Python prints of the one it dropped: the loop raises it instead
        if not (interrupted.is_set() and info.exc_type is KeyboardInterrupt):
            previous_hook(info)

    previous, previous_hook = signal.signal(signal.SIGINT, handler), sys.unraisablehook
    sys.unraisablehook = unraisable
    try:
        yield interrupted
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.unraisablehook = previous_hook


def _completed(running, first_design: dict, interrupted: threading.Event, fill, plan, chunk: int):
    """``(start, columns)`` of each chunk as it completes, its hints said here; more submitted as
    each one ends; an interrupt that Python lost on the way (:func:`_interrupts_kept`) raised at the
    next chunk."""
    for future in running:
        if interrupted.is_set():
            raise KeyboardInterrupt
        start = first_design.pop(future.key)
        try:
            columns, said = future.result()
        except Exception as exc:  # a chunk that raises: its range and the error, in one line
            kind = "" if isinstance(exc, OscarmError) else f"{type(exc).__name__}: "
            raise OscarmError(f"designs {start}..{min(start + chunk, plan.designs) - 1} failed: "
                              f"{kind}{' '.join(str(exc).split())}") from None
        for message in said:  # once per text: this line is the place Python's filter keys on
            warn(message)
        fill()
        yield start, columns


__all__ = ["IN_FLIGHT_PER_THREAD", "SCHEDULER_ADDRESS", "check_not_a_child_process", "check_scheduler", "chunks_on_dask",
           "dask_client", "worker_file", "worker_kernel", "worker_threads"]
