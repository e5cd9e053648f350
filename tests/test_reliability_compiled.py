"""Reliability of the compiled code (issue 11): thread-safe calls, shapes and values refused in
one line, manifests that cannot be edited unnoticed, leftovers of killed builds swept.

Builds nothing of its own: the baked and parametric default models and the default kernel are
the session's (tests/conftest.py's generated folder), shared with the other tests; every
attack edits a copy under tmp_path, and the locking tests drive build_cached with a builder
that compiles nothing.
"""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
from conftest import random_states

import oscarm
from oscarm import FileProblem, InvalidType, InvalidValue, OscarmError, OscarmWarning
from oscarm.cli import main
from oscarm.manifest import MANIFEST, library_digest, manifest_sha256, read_manifest
from oscarm.runtime import build, load, load_closed_loop
from oscarm.runtime.build import build_cached, clean, write_manifest
from oscarm.runtime.library import open_library


@pytest.fixture(scope="module")
def baked():
    return oscarm.compile_model()


@pytest.fixture(scope="module")
def parametric():
    return oscarm.compile_model(parametric=True)


@pytest.fixture(scope="module")
def kernel():
    """The default experiment's kernel folder (what Simulator() and `oscarm simulate` use)."""
    from oscarm.experiment import Experiment
    from oscarm.generation import generate_closed_loop
    from oscarm.urdf import load_description

    return generate_closed_loop(load_description(), Experiment()).folder


def one_line(info) -> str:
    message = str(info.value)
    assert "\n" not in message, message
    return message


# ---- A. thread-safe calls, shapes, thread counts, parameter ranges ------------------------------

def test_two_threads_on_one_model_match_sequential_calls_bit_for_bit(baked):
    n = 5000  # each thread: M and terms for n states, 10,000 calls
    q, v, _ = random_states(baked.nq, baked.joint_names.index("x_b"), n=n)
    reference = [(baked.M(q[i]), baked.terms(q[i], v[i])) for i in range(n)]
    results: dict[int, list] = {0: [None] * n, 1: [None] * n}
    start = threading.Barrier(2)

    def work(k: int):
        start.wait()
        # The two threads walk the states in opposite orders: every call overlaps a call of the
        # other thread on other inputs, which a shared workspace would mix up.
        for i in (range(n) if k == 0 else reversed(range(n))):
            results[k][i] = (baked.M(q[i]), baked.terms(q[i], v[i]))

    threads = [threading.Thread(target=work, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in (0, 1):
        for i, (M, terms) in enumerate(results[k]):
            assert np.array_equal(M, reference[i][0]), (k, i)
            for name, value in terms.items():
                assert np.array_equal(value, reference[i][1][name]), (k, i, name)


def test_a_workspace_refuses_a_wrong_input_count_or_shape(baked):
    ws = baked.workspace("terms")
    q, v = np.array([0.01, 0.3, -0.7]), np.array([0.1, 0.2, 0.3])
    expected = ws(q, v)[0].copy()
    for inputs in [(q,), (q, v, v), (np.array([0.7]), v), (q, np.array([0.7])), (q.reshape(3, 1), v),
                   (q[None, :], v), ("abc", v), (0.5, v), ([0.1, 0.2], v)]:
        with pytest.raises(InvalidValue) as info:
            ws(*inputs)
        assert "terms workspace takes 2 input(s) [q (3,), v (3,)]" in one_line(info)
    assert np.array_equal(ws(list(q), tuple(v))[0], expected)  # sequences of the right length
    assert np.array_equal(baked.M(q), expected)


def test_the_lean_batch_refuses_what_it_would_read_or_write_past(baked, parametric):
    out = [np.empty((8, 3, 3))]
    for bad in (np.zeros((8, 2)), np.zeros((8, 4)), np.zeros(2), np.zeros((8, 3, 1)), np.zeros(24)):
        with pytest.raises(InvalidValue, match=r"input q must have shape \(N, 3\) or \(3,\)") as info:
            baked.batch("M", bad, out=out)
        one_line(info)
    with pytest.raises(InvalidType, match="float64 numpy array"):
        baked.batch("M", np.zeros((8, 3), dtype=np.float32), out=out)
    with pytest.raises(InvalidType, match="float64 numpy array"):
        baked.batch("M", [[0.0] * 3] * 8, out=out)
    with pytest.raises(InvalidValue, match="C-contiguous"):
        baked.batch("M", np.zeros((3, 8)).T, out=out)
    with pytest.raises(InvalidValue, match="output M must have N x 3 x 3 elements"):
        baked.batch("M", np.zeros((8, 3)), out=[np.empty((7, 3, 3))])
    with pytest.raises(InvalidValue, match="expected 1 inputs and 1 outputs, got 2 and 1"):
        baked.batch("M", np.zeros((8, 3)), np.zeros((8, 3)), out=out)
    Q = np.zeros((8, 3))
    with pytest.raises(InvalidValue, match=r"input p must have shape \(N, 9\) or \(9,\)"):
        parametric.batch("M", Q, np.zeros(5), out=out)  # a shared p too short
    parametric.batch("M", Q, parametric.default_parameters.copy(), out=out)
    np.testing.assert_allclose(out[0][3], parametric.M(Q[3]), rtol=1e-13, atol=1e-13)  # the SoA path


@pytest.mark.parametrize("nthreads, error", [(0, InvalidValue), (100_000, InvalidValue), (-1, InvalidValue),
                                             (1.5, InvalidType), (True, InvalidType)])
def test_a_bad_thread_count_is_refused(baked, nthreads, error):
    Q, out = np.zeros((4, 3)), [np.empty((4, 3, 3))]
    with pytest.raises(error, match="nthreads") as info:
        baked.batch("M", Q, out=out, nthreads=nthreads)
    one_line(info)
    baked.batch("M", Q, out=out, nthreads=1)


def test_parameters_out_of_range_are_refused_like_the_parameter_files(parametric):
    q, p = np.array([0.0, 0.3, 0.5]), parametric.default_parameters.copy()
    m2 = parametric.parameter_names.index("m2")
    bad = p.copy()
    bad[m2] = -0.3
    with pytest.raises(InvalidValue, match=r"M: p\[m2\]: a mass must be > 0 \(got -0.3\)") as info:
        parametric.M(q, p=bad)
    one_line(info)
    with pytest.raises(InvalidValue, match=r"p\[1, m2\]: a mass must be > 0"):
        parametric.M(np.stack([q, q]), p=np.stack([p, bad]))  # one set per state
    zero_damping = p.copy()
    zero_damping[parametric.parameter_names.index("Cb")] = 0.0  # a damping may be 0
    assert parametric.M(q, p=zero_damping).shape == (3, 3)
    with pytest.raises(InvalidValue, match="non-finite"):
        parametric.M(q, p=np.where(np.arange(p.size) == m2, np.inf, p))
    assert np.array_equal(parametric.M(q), parametric.M(q, p=p))


# ---- B. manifests that cannot be edited unnoticed ------------------------------------------------

def _edit_joint_names(m):
    m["joint_names"] = ["base", "shoulder", "elbow"]


def _edit_default_m2(m):
    m["inputs"]["parameters"]["m2"]["value"] = 99.0


def _edit_files(m):
    m["files"] = {}


def _edit_output_shape(m, function="M"):
    m["functions"][function]["outputs"][0]["shape"] = [2, 2]


def _edit_files_outside(m):
    m["files"]["../../etc/passwd"] = "0" * 64


def _edit_build(m):
    m["build"] = "x"


ATTACKS = {"joint_names": _edit_joint_names, "default m2 = 99": _edit_default_m2, "files: {}": _edit_files,
           "output shape [2, 2]": _edit_output_shape, "files lists ../../etc/passwd": _edit_files_outside,
           "build: x": _edit_build}
#: Edits of what the library's digest leaves out (the file list, the build record): the
#: manifest's own checks refuse them, the library cannot.
UNSIGNED_ATTACKS = ("files: {}", "files lists ../../etc/passwd", "build: x")


def _attacked_copy(folder: Path, tmp_path: Path, attack, reseal: bool, **kw) -> tuple[Path, dict]:
    copy = tmp_path / folder.name  # the name must still end with the manifest's hash
    shutil.copytree(folder, copy)
    manifest = json.loads((copy / MANIFEST).read_text())
    attack(manifest, **kw)
    if reseal:  # an editor who also recomputes manifest_sha256: the library still disagrees
        write_manifest(copy, manifest)
    else:
        (copy / MANIFEST).write_text(json.dumps(manifest, indent=2))
    return copy, manifest


@pytest.mark.parametrize("reseal", [False, True], ids=["edited", "edited-and-resealed"])
@pytest.mark.parametrize("attack", list(ATTACKS))
def test_an_edited_dynamics_manifest_is_refused_with_its_rebuild_command(baked, tmp_path, attack, reseal):
    copy, manifest = _attacked_copy(baked.folder, tmp_path, ATTACKS[attack], reseal)
    with pytest.raises(OscarmError) as info:
        load(copy)
    message = one_line(info)
    assert "corrupt" in message and "`oscarm generate --force`" in message
    if reseal and attack not in UNSIGNED_ATTACKS:
        # The library's own answer, apart from the byte check read_manifest makes.
        with pytest.raises(OscarmError, match="is not the one liboscarm_model.so was generated for"):
            open_library(copy, manifest)


@pytest.mark.parametrize("reseal", [False, True], ids=["edited", "edited-and-resealed"])
@pytest.mark.parametrize("attack", list(ATTACKS))
def test_an_edited_kernel_manifest_is_refused_with_its_rebuild_command(kernel, tmp_path, attack, reseal):
    kw = {"function": "J"} if attack == "output shape [2, 2]" else {}
    copy, manifest = _attacked_copy(kernel, tmp_path, ATTACKS[attack], reseal, **kw)
    with pytest.raises(OscarmError) as info:
        load_closed_loop(copy)
    message = one_line(info)
    assert "corrupt" in message and "`oscarm generate --closed-loop --force`" in message
    if reseal and attack not in UNSIGNED_ATTACKS:
        with pytest.raises(OscarmError, match="is not the one liboscarm_model.so was generated for"):
            open_library(copy, manifest)


def test_the_rebuild_commands_named_rebuild_those_very_folders(baked, parametric, kernel, capsys):
    """The hints are true: each command names the folder it hints at (a cache hit here)."""
    for argv, folder in ((["generate"], baked.folder), (["generate", "--parametric"], parametric.folder),
                         (["generate", "--closed-loop"], kernel)):
        assert main([*argv, "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["folder"] == str(folder)


def test_a_sealed_folder_reads_back_and_its_digests_are_the_documented_ones(baked):
    manifest = read_manifest(baked.folder)
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    import hashlib

    canonical = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    assert manifest["manifest_sha256"] == hashlib.sha256(canonical).hexdigest() == manifest_sha256(manifest)
    unsigned = {k: v for k, v in body.items()
                if k not in ("files", "created", "build_seconds", "build", "build_key", "source_hash")}
    digest = hashlib.sha256(json.dumps(unsigned, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    assert digest == library_digest(manifest)
    # source_hash: the digest and the sources' checksums, nothing of the build (README, "Studies bigger than one machine").
    sources = {"digest": digest, "sources": {n: manifest["files"][n] for n in ("oscarm_model.c", "functions.json")}}
    assert manifest["source_hash"] == hashlib.sha256(json.dumps(sources, sort_keys=True, separators=(",", ":"))
                                                     .encode()).hexdigest()[:16]
    assert manifest["build_key"] == {k: manifest["build"][k] for k in
                                     ("compiler_version", "flags", "libs", "target_isa", "target_features")}
    assert baked._lib.oscarm_manifest_digest() is not None


# ---- C. leftovers, clean, lock folders, names ----------------------------------------------------

NAME = "demo-baked-0123456789abcdef"


def _fake_build(tmp: Path) -> dict:
    (tmp / "payload").write_text("built")
    (tmp / MANIFEST).write_text("{}")  # every build writes one (clean takes only such folders)
    return {"hash": "0123456789abcdef"}


def _leftover(root: Path, name: str = NAME, kind: str = "tmp") -> Path:
    folder = root / f".{kind}-{name}-k3j_x9ab"
    folder.mkdir(parents=True)
    (folder / "half-written.c").write_text("/* killed */")
    return folder


def test_a_killed_builds_leftovers_are_swept_by_the_next_build_of_that_name(tmp_path):
    root = tmp_path / "gen"
    mine, old, other = _leftover(root), _leftover(root, kind="old"), _leftover(root, "other-baked-0123456789abcdef")
    built = build_cached(root, NAME, "0123456789abcdef", _fake_build, force=False)
    assert not built.cache_hit and (root / NAME / "payload").read_text() == "built"
    assert not mine.exists() and not old.exists()
    assert other.exists()  # another name's: its own next build, or a clean, removes it
    again = _leftover(root)
    build_cached(root, NAME, "0123456789abcdef", _fake_build, force=True)  # a rebuild sweeps too
    assert not again.exists() and (root / NAME / "payload").exists()
    assert sorted(p.name for p in root.iterdir()) == sorted([".locks", NAME, other.name])


def test_clean_sweeps_leftovers_and_skips_what_a_live_build_holds(tmp_path):
    root = tmp_path / "gen"
    build_cached(root, NAME, "0123456789abcdef", _fake_build, force=False)
    dead = _leftover(root, "dead-baked-0123456789abcdef")
    live = _leftover(root, "live-baked-0123456789abcdef")
    (root / "README.md").write_text("kept")
    with build._locked(root, "live-baked-0123456789abcdef"):  # a build in progress
        with pytest.warns(OscarmWarning, match="clean kept 1 folder.*live-baked"):
            removed = clean(root)
        assert live.exists() and not dead.exists() and not (root / NAME).exists()
        assert {p.name for p in removed} >= {NAME, dead.name}
    assert {p.name for p in clean(root)} == {live.name, ".locks"}
    assert [p.name for p in root.iterdir()] == ["README.md"]


def test_a_lock_folder_that_is_a_file_is_one_line(tmp_path):
    root = tmp_path / "gen"
    root.mkdir()
    (root / ".locks").write_text("not a folder")
    with pytest.raises(FileProblem, match=r"\.locks is a file, not a folder") as info:
        build_cached(root, NAME, "0123456789abcdef", _fake_build, force=False)
    one_line(info)


def test_a_generated_dir_that_is_a_file_is_one_line(tmp_path, monkeypatch, capsys):
    target = tmp_path / "generated"
    target.write_text("not a folder")
    with pytest.raises(FileProblem, match="is a file, not a folder") as info:
        build_cached(target, NAME, "0123456789abcdef", _fake_build, force=False)
    one_line(info)
    monkeypatch.setenv("OSCARM_GENERATED_DIR", str(target))
    assert main(["generate"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a file, not a folder" in err[0]
    assert main(["clean"]) == 2


@pytest.mark.skipif(not hasattr(__import__("os"), "geteuid") or __import__("os").geteuid() == 0,
                    reason="root writes into read-only folders")
def test_a_read_only_generated_dir_is_one_line(tmp_path):
    root = tmp_path / "gen"
    root.mkdir()
    root.chmod(0o555)
    try:
        with pytest.raises(FileProblem, match="cannot create the build-lock folder") as info:
            build_cached(root, NAME, "0123456789abcdef", _fake_build, force=False)
        one_line(info)
    finally:
        root.chmod(0o755)


@pytest.mark.parametrize("name", ["../../x", "a/b", ".hidden", ""])
def test_a_folder_name_that_leaves_the_generated_dir_is_refused(tmp_path, name):
    root = tmp_path / "deep" / "gen"
    with pytest.raises((InvalidValue, InvalidType)):  # "" is no string of a name at all
        build_cached(root, name, "0123456789abcdef", _fake_build, force=False)
    with pytest.raises((InvalidValue, InvalidType)):
        with build._locked(root, name):
            pass
    assert not any(p.suffix == ".lock" for p in tmp_path.rglob("*"))
