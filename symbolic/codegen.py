"""Code generation: symbolic Functions -> C -> a shared library in ``generated/``.

One folder per model variant, ``<model>-<variant>-<hash>``, where the hash covers everything
that determines the code: the xacro text, the expanded URDF and parameter values (baked
variant), the parameter names and kinds, the bridge, CasADi and Pinocchio versions, this
module's source, the compiler and its flags and the target instruction set. The folder holds
the C source, the library, the Functions serialized for CasADi's virtual machine and
``manifest.json`` (inputs, functions, file checksums).

Writes are atomic and locked: a build happens in a private temporary folder that is renamed
into place under an exclusive lock, so concurrent generators leave one good copy and a reader
never sees a half-written folder. An existing folder that fails its checksums is an error
unless ``force=True`` rebuilds it.
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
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

import casadi as ca

from oscarm.errors import OscarmError
from oscarm.machine import cpu_flags
from oscarm.runtime.library import FUNCTIONS, LIBRARY, MANIFEST, MANIFEST_SCHEMA, SOURCE, read_manifest, sha256_file
from oscarm.symbolic import _bridge
from oscarm.symbolic.derive import derive
from oscarm.urdf.description import ModelDescription

ENV_DIR = "OSCARM_GENERATED_DIR"
#: Optimisation flags for the generated C. No -ffast-math: results must match Pinocchio to
#: 1e-10 and CasADi's virtual machine to 1e-12. The code links no Eigen, so -march=native is
#: safe here (it is not for code that links Pinocchio's libraries). -fno-math-errno changes no
#: result (nothing reads errno); without it sqrt keeps a call for setting errno, which stops a
#: lane loop with a square root (damped least squares) from vectorising.
CFLAGS = ("-O3", "-march=native", "-fno-math-errno", "-fPIC", "-shared", "-std=gnu11")
SYMBOL_PREFIX = "oscarm_"

_DRIVER = r"""
/* ---- oscarm driver: batched evaluation over states, in the same unit as the code above ---- */
#include <stdlib.h>
typedef int (*oscarm_eval_t)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
typedef int (*oscarm_work_t)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);
static const oscarm_eval_t oscarm_eval_table[] = {@EVAL@};
static const oscarm_work_t oscarm_work_table[] = {@WORK@};
static const int oscarm_n_in[] = {@NIN@};
static const int oscarm_n_out[] = {@NOUT@};

/* Evaluate function `fid` for states i = 0..n-1. Input k of state i starts at
   in[k] + i * in_stride[k] (a stride of 0 shares one input by all states); output k at
   out[k] + i * out_stride[k]. Returns 0, or 1 + the first state whose evaluation failed. */
CASADI_SYMBOL_EXPORT long long oscarm_batch(int fid, long long n, const casadi_real* const* in,
    const long long* in_stride, casadi_real* const* out, const long long* out_stride,
    int nthreads) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  long long failed = 0;
  if (fid < 0 || fid >= (int)(sizeof(oscarm_n_in) / sizeof(int))) return 1;
  oscarm_work_table[fid](&sz_arg, &sz_res, &sz_iw, &sz_w);
#pragma omp parallel num_threads(nthreads > 0 ? nthreads : 1) if(n > 256)
  {
    const casadi_real** arg = (const casadi_real**)calloc(sz_arg + 1, sizeof(*arg));
    casadi_real** res = (casadi_real**)calloc(sz_res + 1, sizeof(*res));
    casadi_int* iw = (casadi_int*)malloc((sz_iw + 1) * sizeof(*iw));
    casadi_real* w = (casadi_real*)malloc((sz_w + 1) * sizeof(*w));
    const int n_in = oscarm_n_in[fid], n_out = oscarm_n_out[fid];
    long long i;
    int k;
#pragma omp for schedule(static)
    for (i = 0; i < n; ++i) {
      for (k = 0; k < n_in; ++k) arg[k] = in[k] + i * in_stride[k];
      for (k = 0; k < n_out; ++k) res[k] = out[k] + i * out_stride[k];
      if (oscarm_eval_table[fid](arg, res, iw, w, 0)) {
#pragma omp critical
        if (!failed || i + 1 < failed) failed = i + 1;
      }
    }
    free(arg); free(res); free(iw); free(w);
  }
  return failed;
}
"""


_FAST_DRIVER = r"""
/* ---- oscarm fast batch: the same functions emitted in SoA layout, 8 states per vector ---- */
typedef void (*oscarm_soa_t)(const double* const*, double* const*);
static const oscarm_soa_t oscarm_soa_table[] = {@SOA@};
@SIZES@
static const int* const oscarm_in_sizes[] = {@INSZ@};
static const int* const oscarm_out_sizes[] = {@OUTSZ@};

/* As oscarm_batch, but states are gathered 8 at a time into structure-of-arrays buffers and
   evaluated by the vectorised code (a short last block repeats its last state). */
CASADI_SYMBOL_EXPORT long long oscarm_batch_fast(int fid, long long n, const casadi_real* const* in,
    const long long* in_stride, casadi_real* const* out, const long long* out_stride, int nthreads) {
  const int n_in = oscarm_n_in[fid], n_out = oscarm_n_out[fid];
  const int* isz = oscarm_in_sizes[fid];
  const int* osz = oscarm_out_sizes[fid];
  long long n_blocks = (n + 7) / 8;
  int total_in = 0, total_out = 0, k;
  if (fid < 0 || fid >= (int)(sizeof(oscarm_n_in) / sizeof(int))) return 1;
  for (k = 0; k < n_in; ++k) total_in += isz[k];
  for (k = 0; k < n_out; ++k) total_out += osz[k];
#pragma omp parallel num_threads(nthreads > 0 ? nthreads : 1) if(n_blocks > 32)
  {
    double* ibuf = (double*)malloc((total_in * 8 + 1) * sizeof(double));
    double* obuf = (double*)malloc((total_out * 8 + 1) * sizeof(double));
    const double* iptr[16];
    double* optr[16];
    long long b;
    int at = 0, kk, e, l;
    for (kk = 0; kk < n_in; ++kk) { iptr[kk] = ibuf + at * 8; at += isz[kk]; }
    at = 0;
    for (kk = 0; kk < n_out; ++kk) { optr[kk] = obuf + at * 8; at += osz[kk]; }
#pragma omp for schedule(static)
    for (b = 0; b < n_blocks; ++b) {
      long long lanes = n - b * 8 < 8 ? n - b * 8 : 8;
      for (kk = 0; kk < n_in; ++kk) {
        double* dst = (double*)iptr[kk];
        for (l = 0; l < 8; ++l) {
          const double* src = in[kk] + (b * 8 + (l < lanes ? l : lanes - 1)) * in_stride[kk];
          for (e = 0; e < isz[kk]; ++e) dst[e * 8 + l] = src[e];
        }
      }
      oscarm_soa_table[fid](iptr, optr);
      for (kk = 0; kk < n_out; ++kk)
        for (l = 0; l < lanes; ++l) {
          double* dst = out[kk] + (b * 8 + l) * out_stride[kk];
          for (e = 0; e < osz[kk]; ++e) dst[e] = optr[kk][e * 8 + l];
        }
    }
    free(ibuf); free(obuf);
  }
  return 0;
}
"""


@dataclass(frozen=True)
class GeneratedModel:
    """A generated folder: where it is, its hash, whether it was reused, its manifest."""

    folder: Path
    hash: str
    cache_hit: bool
    manifest: dict


def generated_root() -> Path:
    """Where generated folders live.

    ``$OSCARM_GENERATED_DIR`` if set; else the source tree's ``generated/`` when oscarm was
    installed from a checkout that has one; else ``~/.cache/oscarm/generated``.
    """
    env = os.environ.get(ENV_DIR)
    if env:
        return Path(env).expanduser().resolve()
    repo = Path(_bridge.SOURCE_DIR) / "generated"
    if repo.is_dir() and os.access(repo, os.W_OK):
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


def _run(cmd: list[str], what: str, cwd: Path | None = None) -> str:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    except OSError as exc:
        raise OscarmError(f"{what}: {exc}") from None
    if proc.returncode != 0:
        first = (proc.stderr or proc.stdout).strip().splitlines()
        raise OscarmError(f"{what} failed: {first[0] if first else 'exit ' + str(proc.returncode)}")
    return proc.stdout + proc.stderr


@functools.lru_cache(maxsize=8)
def compiler_identity(cc: tuple[str, ...]) -> dict:
    """Compiler path, version line, flags, OpenMP support and resolved -march (cached)."""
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
            "target_isa": f"{platform.machine()}/{march}"}


def hash_inputs(description: ModelDescription, parametric: bool, compiler: dict) -> dict:
    """Everything that determines the generated code, as a JSON-able dict."""
    import pinocchio

    pset = description.params
    here = Path(__file__).resolve().parent
    source = hashlib.sha256()
    for module in ("codegen.py", "derive.py", "soa.py"):
        source.update((here / module).read_bytes())
    inputs = {
        "variant": "parametric" if parametric else "baked",
        "xacro": str(pset.xacro),
        # The included files too: the parametric variant is reused across parameter values, so
        # the expanded URDF cannot stand for the xacro's structure.
        "xacro_sha256": _sha256_files([pset.xacro, *description.xacro_includes]),
        "base_joint": pset.base_joint,
        "tip_frame": pset.tip_frame,
        "task_axes": list(pset.task_axes),
        "gravity": {"parameter": pset.gravity_parameter, "direction": list(pset.gravity_direction)},
        "springs": pset.springs,
        "dampers": pset.dampers,
        "parameters": {
            n: {"value": p.value, "unit": p.unit, "kind": p.kind, "source": p.source}
            for n, p in pset.parameters.items()
        },
        "bridge_version": _bridge.BRIDGE_VERSION,
        "casadi_version": ca.__version__,
        "pinocchio_version": pinocchio.__version__,
        "oscarm_codegen_sha256": source.hexdigest(),
        **compiler,
    }
    if not parametric:
        inputs["urdf_sha256"] = hashlib.sha256(description.urdf_xml.encode()).hexdigest()
    return inputs


def _sha256_files(paths) -> str:
    digest = hashlib.sha256()
    for path in paths:
        try:
            digest.update(Path(path).read_bytes())
        except OSError as exc:
            raise OscarmError(f"cannot read {path} for the model hash: {exc.strerror}") from None
    return digest.hexdigest()


def _digest(inputs: dict) -> str:
    hashed = dict(inputs)
    if hashed["variant"] == "parametric":
        # The code of the parametric variant does not depend on the values, only the defaults
        # recorded in the manifest do: one build serves every parameter set.
        hashed["parameters"] = {n: {k: v for k, v in p.items() if k != "value"} for n, p in hashed["parameters"].items()}
    hashed.pop("xacro")  # the path is provenance; its content is hashed
    return hashlib.sha256(json.dumps(hashed, sort_keys=True).encode()).hexdigest()[:16]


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


def _shape(sx: ca.SX) -> list[int]:
    return [int(sx.size1()), int(sx.size2())]


def write_sources(functions: dict[str, ca.Function], folder: Path, extra_c: str = "") -> dict:
    """Write the C source and the serialized Functions into ``folder``; return the function table.

    Each function ``F`` becomes the C symbol ``oscarm_F`` whose outputs are the *row-major*
    flattening of the natural outputs (CasADi stores column-major; transposing first makes the
    memory match numpy's C order). The batch driver and ``extra_c`` follow in the same file.
    """
    cg = ca.CodeGenerator(SOURCE, {"with_header": False, "verbose": False})
    table = {}
    row_majors = {}
    for index, (name, fn) in enumerate(functions.items()):
        ins = fn.sx_in()
        outs = fn.call(ins)
        # Pinocchio's algorithms, run separately, repeat subexpressions (sin q_i, placements);
        # common-subexpression elimination merges them before CasADi writes the C.
        flat = ca.cse([ca.vec(ca.densify(o).T) for o in outs])
        # The compiled code calls the parameter vector plain "p"; its order is in the manifest.
        in_names = ["p" if n.startswith("p(") else n for n in fn.name_in()]
        row_major = ca.Function(SYMBOL_PREFIX + name, ins, flat, in_names, fn.name_out())
        cg.add(row_major)
        row_majors[name] = row_major
        table[name] = {
            "symbol": SYMBOL_PREFIX + name,
            "index": index,
            "inputs": [{"name": n, "shape": _shape(x)} for n, x in zip(in_names, ins)],
            "outputs": [{"name": n, "shape": _shape(x)} for n, x in zip(fn.name_out(), outs)],
        }
    cg.generate(str(folder) + os.sep)
    names = list(table)
    driver = (
        _DRIVER.replace("@EVAL@", ", ".join(SYMBOL_PREFIX + n for n in names))
        .replace("@WORK@", ", ".join(f"{SYMBOL_PREFIX}{n}_work" for n in names))
        .replace("@NIN@", ", ".join(str(len(table[n]["inputs"])) for n in names))
        .replace("@NOUT@", ", ".join(str(len(table[n]["outputs"])) for n in names))
    )
    from oscarm.symbolic.soa import VECTOR_MATH, emit_soa

    soa = [VECTOR_MATH]
    sizes = []
    for n in names:
        soa.append(emit_soa(row_majors[n], f"{SYMBOL_PREFIX}{n}_soa8", 8))
        ins = [i["shape"][0] * i["shape"][1] for i in table[n]["inputs"]] or [0]
        outs = [o["shape"][0] * o["shape"][1] for o in table[n]["outputs"]] or [0]
        sizes.append(f"static const int oscarm_in_sizes_{n}[] = {{{', '.join(map(str, ins))}}};")
        sizes.append(f"static const int oscarm_out_sizes_{n}[] = {{{', '.join(map(str, outs))}}};")
    fast = (
        _FAST_DRIVER.replace("@SOA@", ", ".join(f"{SYMBOL_PREFIX}{n}_soa8" for n in names))
        .replace("@SIZES@", "\n".join(sizes))
        .replace("@INSZ@", ", ".join(f"oscarm_in_sizes_{n}" for n in names))
        .replace("@OUTSZ@", ", ".join(f"oscarm_out_sizes_{n}" for n in names))
    )
    with open(folder / SOURCE, "a") as fh:
        fh.write(driver)
        fh.write("".join(soa))
        fh.write(fast)
        fh.write(extra_c)
    (folder / FUNCTIONS).write_text(json.dumps({n: f.serialize() for n, f in functions.items()}))
    return table


def compile_library(folder: Path, compiler: dict) -> None:
    """Compile ``folder/oscarm_model.c`` into ``folder/liboscarm_model.so``."""
    cmd = [*compiler["compiler"], *compiler["flags"], "-o", LIBRARY, SOURCE, *compiler["libs"]]
    _run(cmd, "compiling the generated code", cwd=folder)


def finish_manifest(tmp: Path, manifest: dict, started: float) -> dict:
    """Add schema, checksums and timing to a manifest and write it (the build's last step)."""
    manifest = {"schema": MANIFEST_SCHEMA, **manifest}
    manifest["files"] = {n: sha256_file(tmp / n) for n in (SOURCE, LIBRARY, FUNCTIONS)}
    manifest["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    manifest["build_seconds"] = round(time.perf_counter() - started, 3)
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))
    return manifest


def build_cached(root: Path, name: str, digest: str, builder, force: bool) -> GeneratedModel:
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


def generate(
    description: ModelDescription,
    *,
    parametric: bool = False,
    force: bool = False,
    root: str | Path | None = None,
) -> GeneratedModel:
    """Generate, compile and record one model variant, or reuse an up-to-date build.

    Parameters
    ----------
    description : ModelDescription
        The checked model (:func:`oscarm.urdf.load_description`).
    parametric : bool, default False
        Build the parametric variant (parameters as input ``p``) instead of the baked one.
    force : bool, default False
        Rebuild even if a build with the same hash exists; mends a corrupt folder.
    root : str or Path, optional
        Parent folder of the generated folders (default: :func:`generated_root`).

    Returns
    -------
    GeneratedModel

    Raises
    ------
    OscarmError
        If no C compiler is found, compilation fails, or an existing folder is corrupt and
        ``force`` is False.
    """
    root = Path(root) if root is not None else generated_root()
    compiler = compiler_identity(tuple(find_compiler()))
    inputs = hash_inputs(description, parametric, compiler)
    digest = _digest(inputs)

    def builder(tmp: Path) -> dict:
        started = time.perf_counter()
        symbolic = derive(description, parametric=parametric)
        table = write_sources(symbolic.functions, tmp)
        compile_library(tmp, inputs)
        return finish_manifest(tmp, {
            "model": description.params.name,
            "variant": inputs["variant"],
            "hash": digest,
            "joint_names": list(description.joint_names),
            "task_axes": list(description.params.task_axes),
            "parameter_names": list(symbolic.parameter_names),
            "field_map": symbolic.field_map.describe() if symbolic.field_map else [],
            "inputs": inputs,
            "functions": table,
        }, started)

    name = f"{description.params.name}-{inputs['variant']}-{digest}"
    return build_cached(root, name, digest, builder, force)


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
