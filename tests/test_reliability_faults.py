"""Faults and concurrency, in real processes: SIGKILL at several moments, 8 builders at once.

A killed ``generate --force`` or ``reproduce`` must leave nothing that a later run would use
as if it were whole: the next run recovers (the folder it loads matches numeric Pinocchio, the
report is complete) and sweeps what the killed one left (``.tmp-*`` build folders,
``.oscarm-out-*`` staging folders). The moments are events a run passes through (started, its
private folder exists, that folder has files), polled every 5 ms, so they land in the same
phase on a slow machine as on a fast one.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from oscarm.generation import generate
from oscarm.runtime import load
from oscarm.urdf import load_description

OSCARM = [sys.executable, "-m", "oscarm"]


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith((".tmp-", ".old-", ".oscarm-out-")))


def _kill_when(cmd: list[str], env: dict, ready, timeout: float = 120.0) -> None:
    """Start ``cmd`` and SIGKILL it once ``ready()`` is true (or it ends by itself first)."""
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    started = time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - started < timeout:
            if ready(time.monotonic() - started):
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.005)
    finally:
        proc.wait()


def _pinocchio_M(description, q):
    model = description.pinocchio_model()
    M = pin.crba(model, model.createData(), q)
    return np.triu(M) + np.triu(M, 1).T


@pytest.mark.slow
def test_sigkill_of_generate_force_at_several_moments_then_the_next_run_recovers(tmp_path, generated_dir):
    description = load_description()
    built = generate(description)  # the session's build, copied: this test builds only when forced
    root = tmp_path / "gen"
    root.mkdir()
    shutil.copytree(built.folder, root / built.folder.name)
    env = {**os.environ, "OSCARM_GENERATED_DIR": str(root)}
    cmd = [*OSCARM, "generate", "--force", "--quiet"]

    def private():
        return [p for p in root.iterdir() if p.name.startswith((".tmp-", ".old-"))]

    moments = {
        "while starting up": lambda t: t > 0.3,
        "as its build folder appears": lambda t: bool(private()),
        "while compiling": lambda t: any(any(p.iterdir()) for p in private() if p.is_dir()),
    }
    q = np.array([0.05, 0.7, 1.3])
    for moment, ready in moments.items():
        _kill_when(cmd, env, ready)
        # Nothing half-built is used: the folder is the old one, whole, or absent (a rebuild).
        folder = root / built.folder.name
        if folder.exists():
            np.testing.assert_allclose(load(folder).M(q), _pinocchio_M(description, q), rtol=0, atol=1e-12,
                                       err_msg=moment)
    proc = subprocess.run([*OSCARM, "generate", "--json"], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    folder = Path(json.loads(proc.stdout)["folder"])
    np.testing.assert_allclose(load(folder).M(q), _pinocchio_M(description, q), rtol=0, atol=1e-12)
    assert _leftovers(root) == []


@pytest.mark.slow
def test_sigkill_of_reproduce_while_it_writes_then_the_next_run_recovers(tmp_path, generated_dir):
    out = tmp_path / "report"
    env = {**os.environ, "OSCARM_GENERATED_DIR": str(generated_dir)}
    cmd = [*OSCARM, "reproduce", "--quick", "--quiet", "--out", str(out)]

    def staging():
        return [p for p in tmp_path.iterdir() if p.name.startswith(".oscarm-out-")]

    # While writing the report: its first files are staged (a kill during the study leaves
    # nothing at all; this moment leaves the most behind).
    _kill_when(cmd, env, lambda t: any(len(list(p.iterdir())) >= 3 for p in staging()))
    assert not out.exists()  # all or nothing: no report until every file of it is written
    assert staging()  # the killed run's staging folder, for the next run to sweep
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    results = json.loads((out / "results.json").read_text())
    for name in results["figures"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert _leftovers(tmp_path) == []  # the killed runs' staging swept by this one


def _generate_in_subprocess(job: tuple[str, dict]) -> tuple[str, list[float]]:
    root, overrides = job
    description = load_description(None, overrides)
    built = generate(description, root=root)
    return built.folder.name, load(built).M(np.array([0.0, 0.6, 1.1])).ravel().tolist()


@pytest.mark.slow
def test_eight_processes_generating_two_models_at_once_leave_one_good_copy_each(tmp_path):
    root = tmp_path / "gen"
    jobs = [(str(root), {})] * 4 + [(str(root), {"m1": 0.6})] * 4
    with multiprocessing.get_context("spawn").Pool(8) as pool:
        results = pool.map(_generate_in_subprocess, jobs)
    names = [name for name, _ in results]
    assert len(set(names[:4])) == 1 and len(set(names[4:])) == 1 and names[0] != names[4]
    assert sorted(p.name for p in root.iterdir() if not p.name.startswith(".")) == sorted({names[0], names[4]})
    assert _leftovers(root) == []
    q = np.array([0.0, 0.6, 1.1])
    for (_, M), overrides in zip(results, [j[1] for j in jobs]):
        np.testing.assert_allclose(np.reshape(M, (3, 3)), _pinocchio_M(load_description(None, overrides), q),
                                   rtol=0, atol=1e-12)


def test_outputs_are_all_or_nothing(tmp_path, monkeypatch):
    """A failing writer changes nothing; a move that fails midway puts the replaced files back;
    a killed run's staging folder (its process gone) is swept by the next write."""
    from oscarm.errors import FileProblem
    from oscarm.runtime.output import write_outputs

    out = tmp_path / "out"

    def text(value):
        return lambda path: path.write_text(value)

    def contents():
        return {p.name: p.read_text() for p in sorted(out.iterdir())}

    write_outputs(out, {"a.txt": text("old a"), "b.txt": text("old b")})

    def disk_full(path):
        raise OSError(28, "No space left on device", str(path))

    with pytest.raises(FileProblem, match="No space left on device"):
        write_outputs(out, {"a.txt": text("new a"), "b.txt": disk_full})
    assert contents() == {"a.txt": "old a", "b.txt": "old b"}

    replace, failed = os.replace, []

    def failing_second_move(src, dst):  # the new b.txt fails to move in, once
        if Path(dst) == out / "b.txt" and not failed:
            failed.append(dst)
            raise OSError(5, "Input/output error", str(dst))
        return replace(src, dst)

    monkeypatch.setattr(os, "replace", failing_second_move)
    with pytest.raises(FileProblem, match="Input/output error"):
        write_outputs(out, {"a.txt": text("new a"), "b.txt": text("new b")})
    monkeypatch.undo()
    assert contents() == {"a.txt": "old a", "b.txt": "old b"}
    assert _leftovers(tmp_path) == []

    killed = tmp_path / ".oscarm-out-out-4999999-x1"  # above any pid_max: that process is gone
    killed.mkdir()
    (killed / "a.txt").write_text("half")
    write_outputs(out, {"a.txt": text("new a")})
    assert contents()["a.txt"] == "new a" and not killed.exists()


def test_clean_removes_only_what_oscarm_wrote(tmp_path):
    """OSCARM_GENERATED_DIR pointed at a folder of one's own by mistake: clean takes the build
    folders and build leftovers, and leaves (and names) everything else."""
    from oscarm.errors import OscarmWarning
    from oscarm.runtime.build import clean

    build = tmp_path / "arm-baked-0123456789abcdef"
    build.mkdir()
    (build / "manifest.json").write_text("{}")
    leftover = tmp_path / ".tmp-arm-baked-0123456789abcdef-k3j_x"
    leftover.mkdir()
    (tmp_path / "docs").mkdir()
    (tmp_path / "thesis.txt").write_text("mine")
    (tmp_path / "notes-baked-0123456789abcdef").mkdir()  # named like a build, no manifest: not ours
    with pytest.warns(OscarmWarning, match="left 3 entries .* alone that oscarm did not write"):
        removed = clean(tmp_path)
    assert sorted(p.name for p in removed if p.name != ".locks") == sorted([build.name, leftover.name])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["docs", "notes-baked-0123456789abcdef", "thesis.txt"]


@pytest.mark.parametrize("progress, path, horizon", [(False, "fast", 2.0), (True, "fast", 2.0),
                                                     (False, "reference", 0.5)],
                         ids=["quiet", "progress bar", "reference path, under 1024 samples"])
def test_an_interrupted_batch_stops_within_it_and_leaves_the_loop_sound(progress, path, horizon, monkeypatch):
    """Ctrl-C (a notebook's stop) 0.2 s into the compiled call of a batch of 40,000 designs (tens
    of millions of design-samples, seconds of work): KeyboardInterrupt says how far it got, short
    of the whole batch (every driver reads the stop every 1024 samples and before each design),
    and only once the compiled call has returned, so the next run on the same loop gives a fresh
    loop's numbers (it crashed when the call outlived its buffers)."""
    import threading

    import oscarm.runtime.simulation as simulation
    from oscarm.experiment import Experiment, Gains
    from oscarm.simulation import Simulator

    # Timed from the call's start, not the run's: a loaded machine's Python set-up of 40,000
    # designs may take longer than 0.2 s, and an interrupt there is Python's own.
    calling, run_interruptible = threading.Event(), simulation._run_interruptible

    def marked(*args, **kwargs):
        calling.set()
        return run_interruptible(*args, **kwargs)

    monkeypatch.setattr(simulation, "_run_interruptible", marked)

    experiment = Experiment(horizon=horizon)
    sim = Simulator(experiment, reference_path=path == "reference")
    total = 40_000 * (experiment.n_samples + 1)
    rng = np.random.default_rng(0)
    batch = Gains.of(rng.uniform(20, 60, (40_000, 2)), rng.uniform(8, 20, (40_000, 2)), 0.0)
    armed = threading.Event()

    def interrupt(signum, frame):
        if armed.is_set():  # only inside the run below: a late signal must not stop pytest
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, interrupt)
    def ctrl_c():
        calling.wait(60)
        time.sleep(0.2)
        os.kill(os.getpid(), signal.SIGINT)

    timer = threading.Thread(target=ctrl_c)
    try:
        armed.set()
        timer.start()
        with pytest.raises(KeyboardInterrupt, match=rf"simulation interrupted after \d+ of {total} ") as info:
            sim.run(batch, store_trajectories=False, progress=progress, path=path)
    finally:
        armed.clear()
        calling.set()
        timer.join()  # sent: a pending handler runs (and ignores it) before the restore
        signal.signal(signal.SIGINT, previous)
    done = int(str(info.value).split("after ")[1].split(" of")[0])
    assert 0 < done < total
    one = Gains.of(40.0, 10.0, 0.0, m=2)
    fresh = Simulator(experiment, reference_path=path == "reference")
    np.testing.assert_array_equal(sim.run(one, path=path).e, fresh.run(one, path=path).e)
