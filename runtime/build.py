"""Build generated C into a shared library, and keep generated folders: no CasADi, no Pinocchio.

A generated folder (written by :mod:`oscarm.symbolic`) holds C sources and a manifest; this
module compiles them with the local C compiler and publishes folders atomically. It needs only
a C compiler, so a machine that received the sources alone (a cluster worker, a target
computer) can build them: :func:`compile_folder`.

The cache: one folder per content hash under :func:`generated_root`. A build happens in a
private temporary folder that is renamed into place under an exclusive lock
(:func:`build_cached`), so concurrent builders leave one good copy, a reader never sees a
half-written folder, and a failed build leaves nothing behind.
"""

from __future__ import annotations

import fcntl
import functools
import json
import os
import platform
import shutil
import subprocess
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from oscarm.errors import OscarmError
from oscarm.machine import cpu_flags, features_from_macros, missing_features
from oscarm.manifest import LIBRARY, MANIFEST, MANIFEST_SCHEMA, REBUILD_HINT, SOURCE, read_manifest, sha256_file

ENV_DIR = "OSCARM_GENERATED_DIR"
#: Optimisation flags for the generated C. No -ffast-math: results must match Pinocchio to
#: 1e-10 and CasADi's virtual machine to 1e-12. The code links no Eigen, so -march=native is
#: safe here (it is not for code that links Pinocchio's libraries). -fno-math-errno changes no
#: result (nothing reads errno); without it sqrt keeps a call for setting errno, which stops a
#: lane loop with a square root (damped least squares) from vectorising.
CFLAGS = ("-O3", "-march=native", "-fno-math-errno", "-fPIC", "-shared", "-std=gnu11")
#: The checkout this module runs from, when it runs from one (an editable install).
_CHECKOUT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class GeneratedModel:
    """A generated folder: where it is, its hash, whether it was reused, its manifest."""

    folder: Path
    hash: str
    cache_hit: bool
    manifest: dict


def generated_root() -> Path:
    """Where generated folders live.

    ``$OSCARM_GENERATED_DIR`` if set; else the checkout's ``generated/`` when oscarm runs from
    a checkout that has a writable one; else ``~/.cache/oscarm/generated``.
    """
    env = os.environ.get(ENV_DIR)
    if env:
        return Path(env).expanduser().resolve()
    repo = _CHECKOUT / "generated"
    if (_CHECKOUT / "pyproject.toml").is_file() and repo.is_dir() and os.access(repo, os.W_OK):
        return repo
    return Path.home() / ".cache" / "oscarm" / "generated"


def find_compiler() -> list[str]:
    """The C compiler command: ``$CC`` or ``cc``, which must be on PATH."""
    cc = os.environ.get("CC", "cc").split()
    if not cc or shutil.which(cc[0]) is None:
        raise OscarmError(
            f"no C compiler found ({cc[0] if cc else 'CC is empty'!r} is not on PATH); "
            "install gcc or set CC"
        )
    return [shutil.which(cc[0]), *cc[1:]]


def _run(cmd: list[str], what: str, cwd: Path | None = None, stdin: str | None = None) -> str:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, input=stdin)
    except OSError as exc:
        raise OscarmError(f"{what}: {exc}") from None
    if proc.returncode != 0:
        first = (proc.stderr or proc.stdout).strip().splitlines()
        raise OscarmError(f"{what} failed: {first[0] if first else 'exit ' + str(proc.returncode)}")
    return proc.stdout + proc.stderr


def compiler_identity(cc: tuple[str, ...] | None = None) -> dict:
    """This machine's C compiler as the hash and the manifest record it (cached per command).

    Returns
    -------
    dict
        ``compiler`` (the command), ``compiler_version`` (its first version line), ``flags``,
        ``libs``, ``openmp`` (whether -fopenmp links), ``target_isa`` (machine/resolved
        -march) and ``target_features``: the CPU flags the resolved target needs
        (:func:`oscarm.machine.features_from_macros`), checked when a library is loaded.
    """
    return _compiler_identity(tuple(cc) if cc else tuple(find_compiler()))


@functools.lru_cache(maxsize=8)
def _compiler_identity(cc: tuple[str, ...]) -> dict:
    version = _run([*cc, "--version"], "querying the C compiler").splitlines()[0]
    march = "unknown"
    try:
        target = _run([*cc, "-march=native", "-Q", "--help=target"], "querying the target")
        for line in target.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0] == "-march=":
                march = parts[1]
                break
    except OscarmError:
        pass
    try:
        macros = _run([*cc, "-march=native", "-dM", "-E", "-x", "c", "-"], "querying the target's features", stdin="")
    except OscarmError:  # a compiler that cannot tell: nothing to check at load time
        macros = ""
    with tempfile.TemporaryDirectory() as tmp:
        probe = Path(tmp) / "omp.c"
        probe.write_text("#include <omp.h>\nint f(void){return omp_get_max_threads();}\n")
        try:
            _run([*cc, "-fopenmp", "-fPIC", "-shared", "-o", str(Path(tmp) / "omp.so"), str(probe)], "probing OpenMP")
            openmp = True
        except OscarmError:
            openmp = False
    flags = list(CFLAGS) + (["-fopenmp"] if openmp else [])
    # GCC prefers 256-bit vectors even where AVX-512 exists; the SoA kernels are written for
    # 8 lanes of doubles.
    if "avx512f" in cpu_flags():
        flags.append("-mprefer-vector-width=512")
    libs = ["-lm"]
    with tempfile.TemporaryDirectory() as tmp:
        probe = Path(tmp) / "mvec.c"
        probe.write_text("double f(double x);\n")
        try:
            _run([*cc, "-fPIC", "-shared", "-o", str(Path(tmp) / "mvec.so"), str(probe), "-lmvec"], "probing libmvec")
            libs.insert(0, "-lmvec")
            flags.append("-DOSCARM_HAVE_LIBMVEC")
        except OscarmError:
            pass
    return {"compiler": list(cc), "compiler_version": version, "flags": flags, "libs": libs, "openmp": openmp,
            "target_isa": f"{platform.machine()}/{march}", "target_features": features_from_macros(macros)}


def compile_library(folder: Path, compiler: dict | None = None) -> dict:
    """Compile ``folder/oscarm_model.c`` into ``folder/liboscarm_model.so``.

    Parameters
    ----------
    folder : Path
        A folder holding the generated source.
    compiler : dict, optional
        A :func:`compiler_identity` (default: this machine's).

    Returns
    -------
    dict
        The build record the manifest keeps: the compiler identity and the seconds it took.
    """
    compiler = compiler or compiler_identity()
    started = time.perf_counter()
    cmd = [*compiler["compiler"], *compiler["flags"], "-o", LIBRARY, SOURCE, *compiler["libs"]]
    _run(cmd, "compiling the generated code", cwd=folder)
    return {**compiler, "seconds": round(time.perf_counter() - started, 3)}


def write_manifest(folder: Path, manifest: dict) -> None:
    """Write ``manifest.json`` atomically (a reader sees the old or the new one, whole)."""
    tmp = folder / f".{MANIFEST}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    os.replace(tmp, folder / MANIFEST)


def compile_folder(folder: str | Path, *, force: bool = False) -> dict:
    """Build a generated folder's library from its C source with this machine's compiler.

    For a folder that travelled without its library, or whose library was built for CPU
    features this machine lacks: the source is verified against the manifest's checksum,
    compiled into a temporary file, moved into place, and the manifest's ``build`` record and
    checksum updated, all under the folder's lock. Needs a C compiler, not CasADi or Pinocchio.

    Parameters
    ----------
    folder : str or Path
        The generated folder.
    force : bool, default False
        Rebuild even if the folder has a library that matches its manifest.

    Returns
    -------
    dict
        The updated manifest.
    """
    folder = Path(folder)
    with _locked(folder.parent, folder.name):
        manifest = read_manifest(folder, verify_files=[SOURCE])
        library = folder / LIBRARY
        runs_here = not missing_features(manifest["build"].get("target_features", ()))
        if not force and runs_here and library.is_file() and manifest["files"].get(LIBRARY) == sha256_file(library):
            return manifest
        with tempfile.TemporaryDirectory(prefix=".build-", dir=folder) as tmp:
            shutil.copy2(folder / SOURCE, Path(tmp) / SOURCE)
            build = compile_library(Path(tmp), compiler_identity())
            os.replace(Path(tmp) / LIBRARY, library)
        manifest["build"] = build
        manifest["files"][LIBRARY] = sha256_file(library)
        write_manifest(folder, manifest)
    return manifest


@contextmanager
def _locked(root: Path, name: str):
    locks = root / ".locks"
    locks.mkdir(parents=True, exist_ok=True)
    with open(locks / f"{name}.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def finish_manifest(tmp: Path, manifest: dict, files: tuple[str, ...], started: float) -> dict:
    """Add schema, checksums and timing to a manifest and write it (a build's last step)."""
    manifest = {"schema": MANIFEST_SCHEMA, **manifest}
    manifest["files"] = {n: sha256_file(tmp / n) for n in files}
    manifest["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    manifest["build_seconds"] = round(time.perf_counter() - started, 3)
    write_manifest(tmp, manifest)
    return manifest


def build_cached(root: Path, name: str, digest: str, builder: Callable[[Path], dict], force: bool) -> GeneratedModel:
    """Reuse ``root/name`` if it exists (verified), else run ``builder(tmp) -> manifest``.

    The build runs in a private temporary folder that is renamed into place under an exclusive
    lock: concurrent callers wait and then find the finished folder; a failed build leaves
    nothing behind.
    """
    folder = root / name
    root.mkdir(parents=True, exist_ok=True)
    with _locked(root, name):
        if folder.exists() and not force:
            return GeneratedModel(folder, digest, True, read_manifest(folder))
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{name}-", dir=root))
        try:
            manifest = builder(tmp)
            if folder.exists():
                trash = Path(tempfile.mkdtemp(prefix=f".old-{name}-", dir=root))
                os.rename(folder, trash / name)
                os.rename(tmp, folder)
                shutil.rmtree(trash, ignore_errors=True)
            else:
                os.rename(tmp, folder)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return GeneratedModel(folder, digest, False, manifest)


def clean(root: str | Path | None = None) -> list[Path]:
    """Remove every generated folder under ``root``; return what was removed."""
    root = Path(root) if root is not None else generated_root()
    removed = []
    if not root.is_dir():
        return removed
    for entry in sorted(root.iterdir()):
        if entry.name == "README.md":
            continue
        if entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


__all__ = ["CFLAGS", "ENV_DIR", "GeneratedModel", "REBUILD_HINT", "build_cached", "clean", "compile_folder",
           "compile_library", "compiler_identity", "find_compiler", "finish_manifest", "generated_root",
           "write_manifest"]
