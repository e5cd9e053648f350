"""Build generated C into a shared library, and keep generated folders: no CasADi, no Pinocchio.

A generated folder (written by :mod:`oscarm.symbolic`) holds C sources and a manifest; this
module compiles them with the local C compiler and publishes folders atomically. It needs only
a C compiler, so a machine that received the sources alone (a cluster worker, a target
computer) can build them: :func:`compile_folder`.

The cache: one folder per content hash under :func:`generated_root`. A build happens in a
private temporary folder that is renamed into place under an exclusive lock
(:func:`build_cached`), so concurrent builders leave one good copy, a reader never sees a
half-written folder, and a failed build leaves nothing behind. A build killed outright leaves
its ``.tmp-<name>-*`` folder; the next build of that name removes it, and so does :func:`clean`,
each only once it holds that name's lock (no live build holds it then).

The locks: one file per folder name in ``<root>/.locks``, held with ``flock`` for the whole
build. A lock file may be removed only by whoever holds it (:func:`clean` does); a process
that then gets the lock of a removed file notices (its path names another file, or none) and
takes the lock again.
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import os
import platform
import re
import shutil
import subprocess
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from oscarm.checks import MODEL_NAME, model_name
from oscarm.errors import FileProblem, InternalError, InvalidValue, OscarmError, file_problem, warn
from oscarm.machine import features_from_macros, missing_features
from oscarm.manifest import (
    FOLDER_NAME,
    LIBRARY,
    MANIFEST,
    MANIFEST_SCHEMA,
    REBUILD_HINT,
    SOURCE,
    SOURCE_FILES,
    UNSIGNED,
    build_key,
    build_key_id,
    library_digest,
    manifest_sha256,
    read_manifest,
    sha256_file,
    source_hash,
    source_units,
)

ENV_DIR = "OSCARM_GENERATED_DIR"
#: The target the generated C is compiled for (GCC's -march): ``native`` unless this variable
#: names one (``x86-64-v3``, say), for a library that must run on every node of a mixed cluster.
ENV_MARCH = "OSCARM_MARCH"
_MARCH = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}\Z")
#: Optimisation flags for the generated C. No -ffast-math: results must match Pinocchio to
#: 1e-10 and CasADi's virtual machine to 1e-12. The target flag (-march=native, or
#: $OSCARM_MARCH) goes after -O3 (:func:`compiler_identity`). The code links no Eigen, so -march=native is
#: safe here (it is not for code that links Pinocchio's libraries). -fno-math-errno changes no
#: result (nothing reads errno); without it sqrt keeps a call for setting errno, which stops a
#: lane loop with a square root (damped least squares) from vectorising. -fno-trapping-math
#: changes no result either (nothing enables floating-point traps; it is not one of the
#: value-changing parts of -ffast-math): without it GCC may not if-convert a select whose value
#: it computes only on one side (an addition "could trap"), which AVX-512's masked instructions
#: absorb but AVX2 cannot, so on an AVX2 machine the emitted 8-lane step stayed scalar code.
CFLAGS = ("-O3", "-fno-math-errno", "-fno-trapping-math", "-fPIC", "-shared", "-std=gnu11")
#: The checkout this module runs from, when it runs from one (an editable install).
_CHECKOUT = Path(__file__).resolve().parent.parent
#: The folder of lock files under the generated root.
LOCKS = ".locks"
#: A build's private folders under the root: ``.tmp-<name>-<random>`` (the build) and
#: ``.old-<name>-<random>`` (the folder a forced build replaces, on its way out). tempfile's
#: random part has no "-", so the name is everything before the last one.
_PRIVATE = re.compile(r"\.(?:tmp|old)-(?P<name>.+)-[a-z0-9_]+\Z")
#: Attempts at a lock whose file a clean keeps removing under us (one retry is the usual case).
_LOCK_TRIES = 100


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
            f"no C compiler found ({cc[0] if cc else 'CC is empty'!r} is not on PATH); install gcc or set CC "
            "(a kernel folder built elsewhere runs without one: oscarm.runtime.load_closed_loop(folder))"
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

    The target is ``-march=native``, or ``-march=$OSCARM_MARCH`` where that is set
    (:data:`ENV_MARCH`).

    Returns
    -------
    dict
        ``compiler`` (the command), ``compiler_version`` (its first version line), ``flags``,
        ``libs``, ``openmp`` (whether -fopenmp links), ``target_isa`` (machine/resolved
        -march) and ``target_features``: the CPU flags the resolved target needs
        (:func:`oscarm.machine.features_from_macros`), checked when a library is loaded.
    """
    march = os.environ.get(ENV_MARCH) or "native"
    if not _MARCH.match(march):
        raise InvalidValue(f"{ENV_MARCH}={march!r} is not a -march target (native, x86-64-v3, znver3, ...)")
    return _compiler_identity(tuple(cc) if cc else tuple(find_compiler()), march)


@functools.lru_cache(maxsize=8)
def _compiler_identity(cc: tuple[str, ...], march_flag: str) -> dict:
    version = _run([*cc, "--version"], "querying the C compiler").splitlines()[0]
    target_flag = f"-march={march_flag}"
    if march_flag != "native":  # a target the compiler does not know: one line here, not at the first build
        try:
            _run([*cc, target_flag, "-fsyntax-only", "-x", "c", "-"], f"the C compiler with {target_flag}", stdin="")
        except OscarmError as exc:
            raise InvalidValue(f"{exc} (is {ENV_MARCH}={march_flag} a target this compiler knows?)") from None
    march = "unknown"
    try:
        target = _run([*cc, target_flag, "-Q", "--help=target"], "querying the target")
        for line in target.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0] == "-march=":
                march = parts[1]
                break
    except OscarmError:
        pass
    try:
        macros = _run([*cc, target_flag, "-dM", "-E", "-x", "c", "-"], "querying the target's features", stdin="")
    except OscarmError:  # a compiler that cannot tell: nothing to check at load time
        macros = ""
    features = features_from_macros(macros)
    missing = missing_features(features) if march_flag != "native" else []
    if missing:  # a library built for it would not load here
        raise InvalidValue(f"{ENV_MARCH}={march_flag} needs CPU features this machine lacks ({', '.join(missing)}): "
                           "name a target this CPU runs (x86-64-v3, say), or unset it")
    with tempfile.TemporaryDirectory() as tmp:
        probe = Path(tmp) / "omp.c"
        probe.write_text("#include <omp.h>\nint f(void){return omp_get_max_threads();}\n")
        try:
            _run([*cc, "-fopenmp", "-fPIC", "-shared", "-o", str(Path(tmp) / "omp.so"), str(probe)], "probing OpenMP")
            openmp = True
        except OscarmError:
            openmp = False
    flags = [CFLAGS[0], target_flag, *CFLAGS[1:]] + (["-fopenmp"] if openmp else [])
    # GCC prefers 256-bit vectors even where AVX-512 exists; the SoA kernels are written for
    # 8 lanes of doubles.
    if "avx512f" in features:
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
            "target_isa": f"{platform.machine()}/{march}", "target_features": features}


def compile_library(folder: Path, compiler: dict | None = None) -> dict:
    """Compile ``folder/oscarm_model.c`` into ``folder/liboscarm_model.so``.

    A source that declares several compilation units (:func:`oscarm.manifest.source_units`) is compiled as
    that many object files at once (one compiler process each, so a kernel builds in about
    the time of its largest unit on as many cores) and linked; the objects are removed. The
    units do not depend on the machine, so the library's code does not either.

    Parameters
    ----------
    folder : Path
        A folder holding the generated source.
    compiler : dict, optional
        A :func:`compiler_identity` (default: this machine's).

    Returns
    -------
    dict
        The build record the manifest keeps: the compiler identity, the compilation units
        and the seconds it took.
    """
    compiler = compiler or compiler_identity()
    cc, flags, libs = compiler["compiler"], compiler["flags"], compiler["libs"]
    started = time.perf_counter()
    units = source_units(folder / SOURCE)
    if units == 1:
        _run([*cc, *flags, "-o", LIBRARY, SOURCE, *libs], "compiling the generated code", cwd=folder)
    else:
        objects = [f".unit{k}.o" for k in range(units)]
        jobs, failed = [], []
        try:
            for k, obj in enumerate(objects):
                jobs.append(subprocess.Popen([*cc, *flags, f"-DOSCARM_UNIT={k}", "-c", "-o", obj, SOURCE], cwd=folder,
                                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
            for k, job in enumerate(jobs):  # every job is waited for, failed or not
                output = job.communicate()[0]
                if job.returncode != 0:
                    first = output.strip().splitlines()
                    failed.append(f"unit {k}: {first[0] if first else 'exit ' + str(job.returncode)}")
        except BaseException as exc:  # a compiler that would not start, or an interrupt: none left running
            for job in jobs:
                job.kill()
                job.wait()
            for obj in objects:
                (folder / obj).unlink(missing_ok=True)
            if isinstance(exc, OSError):
                raise OscarmError(f"compiling the generated code: {exc}") from None
            raise
        try:
            if failed:
                raise OscarmError(f"compiling the generated code failed: {failed[0]}")
            _run([*cc, *flags, "-o", LIBRARY, *objects, *libs], "linking the generated code", cwd=folder)
        finally:
            for obj in objects:
                (folder / obj).unlink(missing_ok=True)
    return {**compiler, "units": units, "seconds": round(time.perf_counter() - started, 3)}


def write_manifest(folder: Path, manifest: dict) -> dict:
    """Seal ``manifest`` and write it as ``manifest.json`` atomically (a reader sees the old or
    the new one, whole).

    Sealing sets, in place, the fields derived from the rest: ``source_hash`` and ``build_key``
    (:func:`oscarm.manifest.source_hash`, :func:`oscarm.manifest.build_key`) and then
    ``manifest_sha256`` (:func:`oscarm.manifest.manifest_sha256`); the sealed manifest is
    returned. Whoever changes a manifest on purpose (a test
    simulating another machine's build record) writes it through here.
    """
    manifest["source_hash"] = source_hash(manifest)
    manifest["build_key"] = build_key(manifest.get("build"))
    manifest["manifest_sha256"] = manifest_sha256(manifest)
    tmp = folder / f".{MANIFEST}.{os.getpid()}.tmp"
    try:
        tmp.write_text(json.dumps(manifest, indent=2), encoding="utf-8")
        os.replace(tmp, folder / MANIFEST)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise file_problem(exc, "cannot write the manifest") from None
    return manifest


def compile_folder(folder: str | Path, *, force: bool = False) -> dict:
    """Build a generated folder's library from its C source with this machine's compiler.

    For a folder that travelled without its library, or whose library was built for CPU
    features this machine lacks: the source is verified against the manifest's checksum (and
    must carry the manifest's digest, :func:`oscarm.manifest.library_digest`, which the new
    library then carries too), compiled into a temporary file, moved into place, and the
    manifest's ``build`` record and checksum updated and the manifest re-sealed, all under the
    folder's lock. Needs a C compiler, not CasADi or Pinocchio.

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
    if not folder.is_dir():
        read_manifest(folder)  # the one-line MissingFile, before a lock folder is made beside it
    with _locked(folder.parent, folder.name):
        manifest = read_manifest(folder, verify_files=[SOURCE])
        # Private build folders of compile_folder runs that were killed (we hold the lock).
        for stale in folder.glob(".build-*"):
            shutil.rmtree(stale, ignore_errors=True)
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


@dataclass(frozen=True)
class KernelSource:
    """A generated folder's sources and manifest, as bytes: what a machine without the folder (a
    cluster worker with no shared filesystem) needs to build its library (:func:`build_source`).

    Attributes
    ----------
    folder : str
        Where the folder is on the machine that packed it (:func:`pack_source`).
    manifest : dict
        Its sealed manifest (with ``source_hash``, and the packer's ``build_key``).
    files : dict of str to bytes
        The :data:`~oscarm.manifest.SOURCE_FILES`.
    oscarm : str
        The oscarm version that packed it, and ``code``, the hash of its Python sources
        (:func:`oscarm_code_hash`): a builder of another version or code refuses it, since the
        rows a worker computes depend on its Python (the metrics, the columns) as well.
    """

    folder: str
    manifest: dict
    files: dict
    oscarm: str
    code: str = ""

    @property
    def source_hash(self) -> str:
        return self.manifest["source_hash"]


@functools.lru_cache(maxsize=1)
def oscarm_code_hash() -> str:
    """16 hex digits of the SHA-256 of every Python source of the installed oscarm package (its
    subpackages followed where they are links, as in a checkout), by relative path."""
    import importlib.util

    sources = {}  # relative path -> bytes, over every folder the package spans (an editable install: two)
    for location in importlib.util.find_spec("oscarm").submodule_search_locations:
        root = Path(location)
        for folder, dirs, names in os.walk(root, followlinks=True):
            dirs[:] = [d for d in dirs if d != "__pycache__"]
            for name in names:
                if name.endswith(".py"):
                    path = Path(folder) / name
                    sources[str(path.relative_to(root))] = path.read_bytes()
    if not sources:
        raise InternalError("no Python sources of oscarm found to hash")
    h = hashlib.sha256()
    for name in sorted(sources):
        h.update(name.encode() + b"\0" + sources[name] + b"\0")
    return h.hexdigest()[:16]


def pack_source(folder: str | Path) -> KernelSource:
    """A generated folder's :class:`KernelSource` (its sources verified against the manifest)."""
    from importlib.metadata import version

    folder = Path(getattr(folder, "folder", folder))
    manifest = read_manifest(folder, verify_files=SOURCE_FILES)
    return KernelSource(str(folder), manifest, {n: (folder / n).read_bytes() for n in SOURCE_FILES}, version("oscarm"),
                        oscarm_code_hash())


def check_source(source: KernelSource) -> None:
    """Refuse a :class:`KernelSource` whose manifest, seal, files or ``source_hash`` disagree, or
    that another oscarm packed (one line)."""
    from importlib.metadata import version

    if not isinstance(source, KernelSource):
        raise InvalidValue(f"a kernel source is a KernelSource (got {type(source).__name__})")
    mine, code = version("oscarm"), oscarm_code_hash()
    if (source.oscarm, source.code) != (mine, code):
        raise FileProblem(f"the kernel source comes from oscarm {source.oscarm} (code {source.code or '?'}), this is "
                          f"oscarm {mine} (code {code}): install the client's version")
    m = source.manifest
    what = f"the kernel source of {Path(source.folder).name}"
    if not isinstance(m, dict) or m.get("schema") != MANIFEST_SCHEMA or m.get("manifest_sha256") != manifest_sha256(m):
        raise FileProblem(f"{what} is corrupt: its manifest is not sealed by this oscarm")
    files = m.get("files") if isinstance(m.get("files"), dict) else {}
    for name in SOURCE_FILES:
        data = source.files.get(name) if isinstance(source.files, dict) else None
        if not isinstance(data, bytes) or hashlib.sha256(data).hexdigest() != files.get(name):
            raise FileProblem(f"{what} is corrupt: {name} does not match its checksum")
    if m.get("source_hash") != source_hash(m) or library_digest(m).encode() not in source.files[SOURCE]:
        raise FileProblem(f"{what} is corrupt: its source_hash or digest does not match its manifest")


def build_source(source: KernelSource, root: str | Path | None = None) -> GeneratedModel:
    """This machine's build of a :class:`KernelSource`: its library compiled here, once.

    The folder is ``<model>-<label>-<source_hash>-<build key id>`` under ``root``: one per
    source and per compiler, flags and target (:func:`oscarm.manifest.build_key`), built under
    its own lock like every generated folder (:func:`build_cached`) and reused after. The
    packer's own folder is used instead when it is in ``root`` already and its build key is
    this machine's (a ``LocalCluster`` on the client's machine). Needs a C compiler, not
    CasADi or Pinocchio.

    Parameters
    ----------
    source : KernelSource
        From :func:`pack_source`, checked (:func:`check_source`).
    root : str or Path, optional
        The generated-code folder (default: :func:`generated_root`).

    Returns
    -------
    GeneratedModel
    """
    check_source(source)
    root = Path(root) if root is not None else generated_root()
    key = build_key(compiler_identity())
    packed = Path(source.folder)
    if packed.parent == root and source.manifest["build_key"] == key and packed.is_dir():
        try:
            manifest = read_manifest(packed, verify_files=[LIBRARY])
            if manifest["source_hash"] == source.source_hash and manifest["build_key"] == key:
                return GeneratedModel(packed, source.source_hash, True, manifest)
        except OscarmError:
            pass  # not usable here: build our own
    match = FOLDER_NAME.match(packed.name)
    label = match["label"] if match else "loop"
    name = f"{model_name(source.manifest['model'])}-{label}-{source.source_hash}-{build_key_id(key)}"

    def builder(tmp: Path) -> dict:
        started = time.perf_counter()
        for file in SOURCE_FILES:
            (tmp / file).write_bytes(source.files[file])
        build = compile_library(tmp, compiler_identity())
        signed = {k: v for k, v in source.manifest.items() if k not in UNSIGNED}
        manifest = finish_manifest(tmp, {**signed, "build": build}, (*SOURCE_FILES, LIBRARY), started)
        if manifest["source_hash"] != source.source_hash:
            raise InternalError(f"building {name} changed its source_hash")
        return manifest

    return build_cached(root, name, source.source_hash, builder, force=False)


def _make_folder(path: Path, what: str) -> None:
    """``path`` as a folder (made if missing), or a one-line :class:`FileProblem`."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise FileProblem(f"{what} {path} is a file, not a folder: move it away") from None
    except OSError as exc:
        raise file_problem(exc, f"cannot create {what}") from None


def _take_lock(root: Path, name: str, wait: bool) -> int | None:
    """The descriptor of ``root/.locks/<name>.lock``, locked exclusively; ``None`` if another
    process holds it and ``wait`` is False."""
    model_name(name, "generated folder name")  # a name such as "../x" would lock outside
    locks = root / LOCKS
    path = locks / f"{name}.lock"
    for _ in range(_LOCK_TRIES):
        _make_folder(locks, "the build-lock folder")
        try:
            # Read-only: flock needs no write access, so a shared read-only cache whose lock
            # files exist can still be read under its locks.
            fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o666)
        except FileNotFoundError:
            continue  # a clean removed the lock folder between the two steps
        except OSError as exc:
            raise file_problem(exc, "cannot open the build lock") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            return None
        except OSError as exc:
            os.close(fd)
            raise file_problem(exc, "cannot take the build lock") from None
        try:
            on_disk, held = os.stat(path), os.fstat(fd)
            if (on_disk.st_dev, on_disk.st_ino) == (held.st_dev, held.st_ino):
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)  # a clean removed this lock file while we waited for it: take the new one
    raise FileProblem(f"cannot take the build lock {path}: it keeps being removed")


@contextmanager
def _locked(root: Path, name: str, *, wait: bool = True, drop: bool = False) -> Iterator[bool]:
    """Hold the build lock of folder ``name`` under ``root``; yields whether it is held.

    ``wait=False``: do not wait for another holder (yields False then). ``drop=True``: remove
    the lock file before letting go of it (:func:`clean`; see the module docstring).
    """
    fd = _take_lock(root, name, wait)
    try:
        yield fd is not None
    finally:
        if fd is not None:
            if drop:
                (root / LOCKS / f"{name}.lock").unlink(missing_ok=True)
            os.close(fd)  # closing the only descriptor releases the flock


def _private_folders(root: Path, name: str | None = None) -> list[Path]:
    """The ``.tmp-`` and ``.old-`` folders of builds under ``root`` (of ``name`` only, if given)."""
    found = []
    for entry in root.iterdir():
        match = _PRIVATE.match(entry.name)
        if match and (name is None or match["name"] == name) and entry.is_dir():
            found.append(entry)
    return found


def finish_manifest(tmp: Path, manifest: dict, files: tuple[str, ...], started: float) -> dict:
    """Add schema, checksums and timing to a manifest, seal it and write it (a build's last step).

    The source, and the library compiled from it, must already carry
    :func:`oscarm.manifest.library_digest` of the result (the fields added here are not in it);
    a source that does not is a bug of the generator, refused before the folder is published.
    """
    manifest = {"schema": MANIFEST_SCHEMA, **manifest}
    manifest["files"] = {n: sha256_file(tmp / n) for n in files}
    manifest["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    manifest["build_seconds"] = round(time.perf_counter() - started, 3)
    if SOURCE in files and library_digest(manifest).encode() not in (tmp / SOURCE).read_bytes():
        raise InternalError(f"the generated {SOURCE} carries another manifest's digest than the one written")
    return write_manifest(tmp, manifest)


def build_cached(root: Path, name: str, digest: str, builder: Callable[[Path], dict], force: bool) -> GeneratedModel:
    """Reuse ``root/name`` if it exists (verified), else run ``builder(tmp) -> manifest``.

    The build runs in a private temporary folder that is renamed into place under an exclusive
    lock: concurrent callers wait and then find the finished folder; a failed build leaves
    nothing behind, and the leftovers of a killed one (``.tmp-<name>-*``, ``.old-<name>-*``)
    are removed here, under the lock, before anything else.

    Raises
    ------
    FileProblem
        If ``root`` or its ``.locks`` is a file, or cannot be written.
    InvalidValue
        If ``name`` is not a valid folder name (:func:`oscarm.checks.model_name`).
    """
    model_name(name, "generated folder name")
    folder = root / name
    _make_folder(root, "the generated-code folder")
    with _locked(root, name):
        for stale in _private_folders(root, name):  # no live build of `name`: we hold its lock
            shutil.rmtree(stale, ignore_errors=True)
        if folder.exists() and not force:
            return GeneratedModel(folder, digest, True, read_manifest(folder))
        try:
            tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{name}-", dir=root))
        except OSError as exc:
            raise file_problem(exc, "cannot create a build folder in the generated-code folder") from None
        try:
            manifest = builder(tmp)
            if folder.exists():
                trash = Path(tempfile.mkdtemp(prefix=f".old-{name}-", dir=root))
                os.rename(folder, trash / name)
                os.rename(tmp, folder)
                shutil.rmtree(trash, ignore_errors=True)
            else:
                os.rename(tmp, folder)
        except OscarmError:
            raise
        except OSError as exc:  # a full disk, a permission: one line, not a traceback
            raise file_problem(exc, f"building {name}") from None
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return GeneratedModel(folder, digest, False, manifest)


def clean(root: str | Path | None = None) -> list[Path]:
    """Remove every generated folder under ``root`` that no build holds; return what was removed.

    Only what oscarm wrote is removed (build folders named ``<model>-<variant>-<hash>`` with a
    manifest, and the private folders of builds); anything else is left alone and named in a
    warning. Every folder, and every leftover of a killed build, is removed under its build lock, taken
    without waiting: a folder being built or rebuilt at this moment (its lock held by a live
    process) is skipped, kept whole, and named in one :class:`~oscarm.errors.OscarmWarning`,
    so a clean never breaks a build in progress nor waits for one. The lock files go too (each
    removed by its holder, see the module docstring), and ``.locks`` once empty; ``README.md``
    stays.

    Parameters
    ----------
    root : str or Path, optional
        The generated-code folder (default: :func:`generated_root`).

    Returns
    -------
    list of Path
        The entries removed.

    Raises
    ------
    FileProblem
        If ``root`` is a file, or an entry cannot be removed.
    """
    root = Path(root) if root is not None else generated_root()
    removed: list[Path] = []
    if not root.exists():
        return removed
    if not root.is_dir():
        raise FileProblem(f"the generated-code folder {root} is a file, not a folder")
    busy, foreign = [], []
    for entry in sorted(root.iterdir()):
        if entry.name in ("README.md", LOCKS):
            continue
        private = _PRIVATE.match(entry.name)
        name = private["name"] if private else entry.name
        # Only what oscarm writes: a build folder (<model>-<variant>-<hash>, with its manifest)
        # or a build's private folder. Anything else is someone's file in a folder that
        # OSCARM_GENERATED_DIR named by mistake ($HOME, say): left alone, and said so.
        ours = entry.is_dir() and not entry.is_symlink() and MODEL_NAME.match(name) and (
            private or (FOLDER_NAME.match(entry.name) and (entry / MANIFEST).is_file()))
        if not ours:
            foreign.append(entry.name)
            continue
        with _locked(root, name, wait=False, drop=not private) as held:
            if not held:
                busy.append(entry.name)
                continue
            _remove(entry)
        removed.append(entry)
    locks = root / LOCKS
    if locks.is_dir() and not locks.is_symlink():
        for lock in sorted(locks.iterdir()):
            name = lock.name.removesuffix(".lock")
            if lock.name.endswith(".lock") and MODEL_NAME.match(name):
                with _locked(root, name, wait=False, drop=True):
                    pass  # held by a live build: kept
        try:
            locks.rmdir()
            removed.append(locks)
        except OSError:
            pass  # a lock still held (or just taken): the folder stays
    if busy:
        warn(f"clean kept {len(busy)} folder(s) a build is writing now: {', '.join(busy)}; run it again when the "
             "build ends")
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        warn(f"clean left {len(foreign)} entr{'y' if len(foreign) == 1 else 'ies'} of {root} alone that oscarm did "
             f"not write: {shown}")
    return removed


def _remove(entry: Path) -> None:
    try:
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink(missing_ok=True)
    except OSError as exc:
        raise file_problem(exc, "cannot remove a generated folder") from None


__all__ = ["CFLAGS", "ENV_DIR", "ENV_MARCH", "LOCKS", "GeneratedModel", "KernelSource", "REBUILD_HINT", "build_cached",
           "build_source", "check_source", "clean", "compile_folder", "oscarm_code_hash", "pack_source",
           "compile_library", "compiler_identity", "find_compiler", "finish_manifest", "generated_root",
           "write_manifest"]
