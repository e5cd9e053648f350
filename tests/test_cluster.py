"""Studies on real Dask processes on 127.0.0.1 (oscarm.tuning.cluster): the same rows as the local run.

References: the local run (this process, OpenMP) of the same study, column by column, bit for
bit where the workers' build key is the client's; to rounding (1e-9 relative, settling time
within one sample, the same flags) where the workers build for another target (x86-64-v2, no
FMA). Every Dask process is started in its own process group and killed with it; each test is
cut off after 60 s.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from oscarm.errors import FileProblem, OscarmError  # noqa: E402
from oscarm.experiment import Experiment  # noqa: E402
from oscarm.manifest import FOLDER_NAME, build_key_id, manifest_sha256, read_manifest  # noqa: E402
from oscarm.runtime.build import build_source, check_source, pack_source  # noqa: E402
from oscarm.simulation import Simulator  # noqa: E402
from oscarm.tuning.study import montecarlo, read_study  # noqa: E402

DASK = str(Path(sys.executable).parent / "dask")
REPO = Path(__file__).resolve().parent.parent
LIMIT_S = 60


@pytest.fixture(autouse=True)
def cut_off():
    """Each test at most LIMIT_S seconds (a hung cluster fails the test, it does not hang CI)."""
    def expire(*_):
        raise TimeoutError(f"the test ran past {LIMIT_S} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(LIMIT_S)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


@pytest.fixture(scope="module")
def sim():
    return Simulator(Experiment(horizon=0.5))


def _kill(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


@contextmanager
def dask_cluster(tmp: Path, n_workers: int = 2, env: dict | None = None):
    """A ``dask scheduler`` on 127.0.0.1 (port 0) and ``n_workers`` ``dask worker`` processes of one
    thread, each with its own empty OSCARM_GENERATED_DIR: yields (address, worker processes)."""
    from distributed import Client

    procs, file = [], tmp / "scheduler.json"
    try:
        with open(tmp / "scheduler.log", "w") as log:
            procs.append(subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                           "--scheduler-file", str(file)], stdout=log, stderr=subprocess.STDOUT,
                                          start_new_session=True))
        deadline = time.monotonic() + 30
        while not file.is_file() or "address" not in file.read_text():
            assert procs[0].poll() is None and time.monotonic() < deadline, (tmp / "scheduler.log").read_text()
            time.sleep(0.1)
        address = json.loads(file.read_text())["address"]
        for i in range(n_workers):
            # Each worker in a folder of its own, as on another machine: the client's relative
            # paths do not reach its files.
            home, tmpdir = tmp / f"worker{i}-home", tmp / f"worker{i}-tmp"
            home.mkdir(exist_ok=True)
            tmpdir.mkdir(exist_ok=True)
            worker_env = {**os.environ, "OSCARM_GENERATED_DIR": str(tmp / f"worker{i}"), "TMPDIR": str(tmpdir),
                          **(env or {})}
            with open(tmp / f"worker{i}.log", "w") as log:
                procs.append(subprocess.Popen([DASK, "worker", address, "--nthreads", "1", "--no-dashboard",
                                               "--host", "127.0.0.1", "--name", f"w{i}",
                                               "--local-directory", str(tmp / f"worker{i}-scratch")], env=worker_env,
                                              stdout=log,
                                              stderr=subprocess.STDOUT, start_new_session=True, cwd=home))
        with Client(address, timeout="20s") as client:
            client.wait_for_workers(n_workers, timeout=30)
        yield address, procs[1:]
    finally:
        for proc in procs:
            _kill(proc)


def _columns(folder) -> dict:
    table = read_study(folder)
    return {name: table[name].to_numpy(zero_copy_only=False) for name in table.column_names}


def _assert_identical(actual: dict, expected: dict) -> None:
    assert list(actual) == list(expected)
    for name, column in expected.items():
        if column.dtype == object:
            assert list(actual[name]) == list(column), name
        else:
            np.testing.assert_array_equal(actual[name], column, err_msg=name)


MC = dict(samples=60, spread=0.2, seed=5, chunk=20)


@pytest.mark.slow
def test_a_remote_cluster_without_a_shared_folder_gives_the_local_rows_bit_for_bit(sim, tmp_path):
    local = montecarlo(**MC, simulator=sim, out=tmp_path / "local")
    with dask_cluster(tmp_path) as (address, _):
        remote = montecarlo(**MC, simulator=sim, out=tmp_path / "remote", scheduler=address, timeout=20)
    _assert_identical(_columns(remote.out), _columns(local.out))
    assert remote.designs == local.designs == 60 and remote.chunks == 3
    # Each worker that ran a chunk built the broadcast sources into its own, otherwise empty, cache.
    source_hash = sim.loop.manifest["source_hash"]
    built = [f for i in range(2) for f in (tmp_path / f"worker{i}").glob(f"*-loop-{source_hash}-*")]
    assert built, "no worker built the kernel"
    for folder in built:
        manifest = read_manifest(folder)
        assert FOLDER_NAME.match(folder.name)["built"] and folder.name.endswith(build_key_id(manifest["build_key"]))
        assert manifest["source_hash"] == source_hash and manifest["build_key"] == sim.loop.manifest["build_key"]


@pytest.mark.slow
def test_a_csv_excitation_reaches_workers_that_cannot_see_the_clients_files(tmp_path, monkeypatch):
    """The base pushed by a CSV the client names by a relative path: remote workers (each in a
    folder of its own) get its bytes with the chunks; their rows equal the local ones bit for bit,
    and differ from the same study without the push."""
    monkeypatch.chdir(tmp_path)
    Path("push.csv").write_text("t [s],joint,value [N]\n0.0,x_b,0.0\n0.1,x_b,6.0\n0.2,x_b,-3.0\n0.5,x_b,0.0\n")
    pushed = Simulator(Experiment(horizon=0.5, disturbance="force", disturbance_file="push.csv"))
    study = dict(samples=40, spread=0.2, seed=5, chunk=20)
    local = montecarlo(**study, simulator=pushed, out=tmp_path / "local")
    with dask_cluster(tmp_path) as (address, _):
        remote = montecarlo(**study, simulator=pushed, out=tmp_path / "remote", scheduler=address, timeout=20)
    _assert_identical(_columns(remote.out), _columns(local.out))
    # The bytes went into the Dask worker's own directory (which Dask removes with the worker),
    # none into the machine's temporary folder.
    received = [path for i in range(2) for path in (tmp_path / f"worker{i}-scratch").rglob("push.csv")]
    assert received and all(path.read_bytes() == Path("push.csv").read_bytes() for path in received)
    assert not [path for i in range(2) for path in (tmp_path / f"worker{i}-tmp").rglob("*") if path.is_file()]
    calm = montecarlo(**study, simulator=Simulator(Experiment(horizon=0.5)), out=tmp_path / "calm")
    assert np.nanmax(np.abs(_columns(calm.out)["base_rms"] - _columns(local.out)["base_rms"])) > 1e-3


@pytest.mark.slow
def test_a_worker_killed_mid_study_changes_nothing(sim, tmp_path):
    import threading

    study = dict(samples=24000, spread=0.2, seed=9, chunk=600)
    local = montecarlo(**study, simulator=sim, out=tmp_path / "local")
    with dask_cluster(tmp_path) as (address, workers):
        out, result = tmp_path / "remote", {}

        def client():
            try:
                result["r"] = montecarlo(**study, simulator=sim, out=out, scheduler=address, timeout=20)
            except Exception as exc:  # the test's failure, not a KeyError after it
                result["error"] = exc

        run = threading.Thread(target=client)
        run.start()
        while len(list(out.glob("part-*.parquet"))) < 2:
            assert run.is_alive(), "the study ended before a worker could be killed"
            time.sleep(0.01)
        _kill(workers[1])
        parts_at_kill = len(list(out.glob("part-*.parquet")))
        run.join(LIMIT_S)
    assert parts_at_kill < 40, "the kill came after the study's end"
    assert "error" not in result, result.get("error")
    assert result["r"].chunks == 40
    _assert_identical(_columns(out), _columns(local.out))


@pytest.mark.slow
def test_a_killed_client_is_completed_by_resume(sim, tmp_path, capsys):
    from test_bad_input import run_cli

    argv = ["montecarlo", "--samples", "24000", "--spread", "0.2", "--seed", "11", "--horizon", "0.5",
            "--chunk", "600", "--quiet"]
    out = tmp_path / "study"
    client = subprocess.Popen([sys.executable, "-m", "oscarm", *argv, "--workers", "2", "--out", str(out)],
                              cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        while len(list(out.glob("part-*.parquet"))) < 3:
            assert client.poll() is None, client.stderr.read().decode()
            time.sleep(0.01)
    finally:
        _kill(client)  # the client and its LocalCluster: one process group
    done = sorted(out.glob("part-*.parquet"))
    assert 3 <= len(done) < 40, "the kill came after the study's end"
    stamps = {p.name: p.stat().st_mtime_ns for p in done}
    code, _, err = run_cli([*argv, "--out", str(out), "--resume"], capsys)
    assert code == 0, err
    assert all(p.stat().st_mtime_ns == stamps[p.name] for p in done)  # the finished parts were kept
    assert len(list(out.glob("part-*.parquet"))) == 40 and not list(out.glob(".part-*"))
    code, _, err = run_cli([*argv, "--out", str(tmp_path / "whole")], capsys)
    assert code == 0, err
    _assert_identical(_columns(out), _columns(tmp_path / "whole"))


@pytest.mark.slow
def test_workers_built_for_another_target_agree_to_rounding(sim, tmp_path, monkeypatch):
    local = montecarlo(**MC, simulator=sim, out=tmp_path / "local")
    monkeypatch.setenv("OSCARM_MARCH", "x86-64-v2")  # the LocalCluster's workers are spawned with it
    other = montecarlo(**MC, simulator=sim, out=tmp_path / "v2", workers=2)
    built = list(Path(os.environ["OSCARM_GENERATED_DIR"]).glob(f"*-loop-{sim.loop.manifest['source_hash']}-*"))
    assert built and all(read_manifest(f)["build_key"]["target_isa"].endswith("x86-64-v2") for f in built)
    a, b = _columns(other.out), _columns(local.out)
    assert list(a) == list(b)
    dt = sim.experiment.dt
    for name in b:
        if name.startswith("settling_time"):
            np.testing.assert_allclose(a[name], b[name], rtol=0, atol=dt * (1 + 1e-9), err_msg=name)
        elif b[name].dtype.kind == "f":
            np.testing.assert_allclose(a[name], b[name], rtol=1e-9, atol=0, err_msg=name)
        else:
            assert list(a[name]) == list(b[name]), name  # design, routh_stable, diverged, diverged_reason


@pytest.mark.slow
def test_a_worker_without_a_compiler_is_named_in_one_line(sim, tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    monkeypatch.setenv("OSCARM_GENERATED_DIR", str(tmp_path / "empty"))  # no build to reuse
    with pytest.raises(OscarmError) as info:
        montecarlo(**MC, simulator=sim, out=tmp_path / "out", workers=1)
    message = str(info.value)
    assert "\n" not in message and message.startswith("designs ") and "worker tcp://127.0.0.1:" in message
    assert "no C compiler found" in message


def test_a_kernel_source_from_another_version_or_altered_is_refused(sim, tmp_path):
    source = pack_source(sim.loop.folder)
    check_source(source)
    with pytest.raises(OscarmError, match=r"comes from oscarm 0\.0\.1 \(code [0-9a-f]{16}\), this is oscarm .*install the "
                                          "client's version"):
        check_source(replace(source, oscarm="0.0.1"))
    with pytest.raises(OscarmError, match=r"\(code 0000000000000000\), this is oscarm"):  # the same version, other code
        check_source(replace(source, code="0" * 16))
    altered = {**source.files, "oscarm_model.c": source.files["oscarm_model.c"].replace(b"double", b"float ", 1)}
    with pytest.raises(FileProblem, match="oscarm_model.c does not match its checksum"):
        build_source(replace(source, files=altered), tmp_path)
    edited = dict(source.manifest, hash="0" * 16)
    with pytest.raises(FileProblem, match="not sealed"):
        build_source(replace(source, manifest=edited), tmp_path)
    resealed = dict(source.manifest, source_hash="0" * 16)
    resealed["manifest_sha256"] = manifest_sha256(resealed)  # sealed again by hand: the source_hash still disagrees
    with pytest.raises(OscarmError, match="its source_hash or digest does not match its manifest"):
        build_source(replace(source, manifest=resealed), tmp_path)
    assert not list(tmp_path.iterdir())  # nothing built from a refused source


@pytest.mark.slow
def test_ctrl_c_stops_a_local_cluster_study_in_one_line(tmp_path):
    """Ctrl-C to the terminal's process group (the client and the LocalCluster's workers) while
    a study runs: the client stops in one line ('interrupted', status 130) and no worker prints
    a traceback (they start with SIGINT ignored and are closed by the client)."""
    out = tmp_path / "mc"
    # The child starts with SIGINT as a terminal's child does (not ignored, whatever runs the tests).
    previous = signal.signal(signal.SIGINT, signal.SIG_DFL)
    try:
        proc = subprocess.Popen([str(Path(sys.executable).parent / "oscarm"), "montecarlo", "--samples", "400000",
                                 "--spread", "0.1", "--workers", "2", "--out", str(out), "--chunk", "2000", "--quiet"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    finally:
        signal.signal(signal.SIGINT, previous)
    try:
        while not list(out.glob("part-*.parquet")):
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        _kill(proc)
    assert proc.returncode == 130 and err.decode() == "oscarm: interrupted\n"


@pytest.mark.slow
def test_a_script_without_a_main_guard_is_told_in_one_line(tmp_path):
    """A script that starts a study on workers at module level: each worker process, importing
    the script again, refuses to start one itself, and the script's own error is one line
    naming the guard (it was a page of Dask tracebacks and a lock held by 'another run')."""
    script = tmp_path / "study.py"
    script.write_text("from oscarm.experiment import Experiment\nfrom oscarm.simulation import Simulator\n"
                      "from oscarm.tuning.study import montecarlo\n"
                      f"montecarlo(8, 0.1, 0, simulator=Simulator(Experiment(horizon=0.1)), out={str(tmp_path / 'mc')!r}, "
                      "workers=2)\n")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=LIMIT_S - 5, cwd=tmp_path)
    assert run.returncode == 1
    assert run.stderr.splitlines()[-1] == (
        "oscarm.errors.OscarmError: the Dask LocalCluster's worker processes did not start (Nanny failed to start.); "
        'their own errors are printed above (a script that starts its study at module level needs '
        '`if __name__ == "__main__":`)')
    assert "but this is a child process: a script whose study runs on workers must start it under" in run.stderr
    # A guarded script runs, also where a runner swapped __main__ after multiprocessing was imported.
    script.write_text("import sys, types, multiprocessing\nsys.modules['__main__'] = types.ModuleType('__main__')\n"
                      + script.read_text().replace("montecarlo(8", "if __name__ == '__main__':\n    montecarlo(8")
                      .replace("/mc'", "/guarded'"))
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=LIMIT_S - 5, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert len(list((tmp_path / "guarded").glob("part-*.parquet"))) == 1


def test_an_interrupt_python_drops_in_a_gc_callback_is_kept(capsys):
    """Ctrl-C arriving while distributed's garbage-collector callback runs: Python drops the
    KeyboardInterrupt the handler raises there ("Exception ignored in ...", and a study then ran
    to its end). Here the Event keeps it, nothing is printed, and the chunk loop raises it."""
    import gc

    from oscarm.tuning.cluster import _completed, _interrupts_kept

    def callback(phase, info):
        if phase == "start":
            signal.raise_signal(signal.SIGINT)

    with _interrupts_kept() as interrupted:
        gc.callbacks.append(callback)
        try:
            gc.collect()  # the handler raises inside the callback; Python drops it
        finally:
            gc.callbacks.remove(callback)
        assert interrupted.is_set()
        with pytest.raises(KeyboardInterrupt):
            next(_completed(iter([object()]), {}, interrupted, lambda: None, None, 1))
    assert capsys.readouterr().err == ""
    # A caller's own SIGINT handling (ignored, or a handler of its own) is left as it is.
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with _interrupts_kept() as interrupted:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            signal.raise_signal(signal.SIGINT)
        assert not interrupted.is_set() and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)
