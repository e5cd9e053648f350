"""Load a generated model and call its compiled dynamics from Python with numpy arrays.

No Pinocchio and no CasADi are imported here: a folder under ``generated/`` holds a shared
library of C functions and a manifest describing them, and ctypes calls them.

Two call styles
---------------
*Safe*: ``model.M(q)`` checks shapes and returns fresh arrays; ``q`` of shape (nq,) gives one
state, shape (N, nq) a batch evaluated in C over all cores, with outputs of shape (N, ...).

*Lean*: ``ws = model.workspace("terms")`` preallocates inputs, outputs and C work arrays;
``ws(q, v)`` copies the inputs and returns the output arrays themselves, which the next call
overwrites. ``model.batch(name, q, v, out=...)`` is the lean batch: it writes into the arrays
you pass.
"""

from __future__ import annotations

import ctypes
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from oscarm.errors import OscarmError
from oscarm.machine import ISA_MACROS, cpu_flags, cpu_name, missing_features
from oscarm.manifest import LIBRARY, REBUILD_HINT, read_manifest

_LL, _VP = ctypes.c_longlong, ctypes.c_void_p
#: ctypes signature of the batch drivers oscarm_batch and oscarm_batch_fast (templates/batch.c).
BATCH_ARGTYPES = (ctypes.c_int, _LL, _VP, _VP, _VP, _VP, ctypes.c_int)


def open_library(folder: Path, manifest: dict) -> ctypes.CDLL:
    """Load a generated folder's shared library, after checking this CPU can run it.

    The library was compiled for the build machine's resolved ``-march=native``; the manifest
    records the instruction-set extensions that target needs, and a CPU without one of them
    would crash on the first such instruction, so it is refused here in one line.
    """
    build = manifest.get("build", {})
    missing = missing_features(build.get("target_features", ()))
    if missing:
        offered = sorted(cpu_flags() & set(ISA_MACROS.values()))
        raise OscarmError(
            f"{folder.name} was built for {build.get('target_isa', 'another CPU')}, which needs the CPU features "
            f"{', '.join(build.get('target_features', ()))}; this CPU ({cpu_name()}) offers {', '.join(offered)} and "
            f"lacks {', '.join(missing)}: rebuild it here with oscarm.runtime.build.compile_folder(folder)"
        )
    try:
        return ctypes.CDLL(str(folder / LIBRARY))
    except OSError as exc:
        raise OscarmError(f"{folder} is corrupt: {LIBRARY} does not load ({exc}); {REBUILD_HINT}") from None


@dataclass(frozen=True)
class Signature:
    """Inputs and outputs of one compiled function: names and shapes (rows, cols)."""

    name: str
    symbol: str
    index: int
    inputs: tuple[tuple[str, tuple[int, int]], ...]
    outputs: tuple[tuple[str, tuple[int, int]], ...]

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.outputs)


def _out_shape(shape: tuple[int, int]) -> tuple[int, ...]:
    rows, cols = shape
    if rows == 1 and cols == 1:
        return ()
    return (rows,) if cols == 1 else (rows, cols)


class Workspace:
    """Preallocated buffers for lean calls of one compiled function (one state at a time).

    ``ws(*inputs)`` copies each input into ``ws.inputs[k]``, runs the C function and returns
    ``ws.outputs`` (a tuple of arrays in the function's output order). The returned arrays are
    the workspace's own and are overwritten by the next call; copy them to keep them. To skip
    even the input copy, write into ``ws.inputs[k]`` and call ``ws.run()``.
    """

    def __init__(self, lib: ctypes.CDLL, signature: Signature):
        self.signature = signature
        fn = getattr(lib, signature.symbol)
        fn.restype = ctypes.c_int
        fn.argtypes = (_VP, _VP, _VP, _VP, ctypes.c_int)
        work = getattr(lib, signature.symbol + "_work")
        work.restype = ctypes.c_int
        work.argtypes = (_VP, _VP, _VP, _VP)
        sizes = [ctypes.c_longlong() for _ in range(4)]
        if work(*[ctypes.byref(s) for s in sizes]):
            raise OscarmError(f"{signature.symbol}_work failed")
        sz_arg, sz_res, sz_iw, sz_w = (max(1, s.value) for s in sizes)
        self.inputs = tuple(np.zeros(r * c) for _, (r, c) in signature.inputs)
        self.outputs = tuple(np.zeros(_out_shape(shape) or (1,)) for _, shape in signature.outputs)
        self._scalar = tuple(_out_shape(shape) == () for _, shape in signature.outputs)
        self._iw = np.zeros(sz_iw, dtype=np.int64)
        self._w = np.zeros(sz_w)
        self._arg = (ctypes.c_void_p * sz_arg)(*[a.ctypes.data for a in self.inputs])
        self._res = (ctypes.c_void_p * sz_res)(*[o.ctypes.data for o in self.outputs])
        self._fn = fn
        self._args = (self._arg, self._res, self._iw.ctypes.data_as(ctypes.c_void_p),
                      self._w.ctypes.data_as(ctypes.c_void_p), 0)

    def run(self) -> tuple[np.ndarray, ...]:
        """Evaluate on the current contents of ``self.inputs``; return ``self.outputs``."""
        if self._fn(*self._args):
            raise OscarmError(f"{self.signature.name} failed in the compiled code")
        return self.outputs

    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        # The call is repeated from run() rather than delegated: one Python call less on a ~1 us path.
        for buf, x in zip(self.inputs, inputs):
            buf[:] = x
        if self._fn(*self._args):
            raise OscarmError(f"{self.signature.name} failed in the compiled code")
        return self.outputs


class CompiledModel:
    """The compiled dynamics of one generated model variant.

    Every term of :data:`oscarm.symbolic.SIGNATURES` is a method of the same name taking numpy
    arrays: ``M(q)``, ``nle(q, v)``, ``g(q)``, ``C(q, v)``, ``K()``, ``D()``, ``J(q)``,
    ``Jdot(q, v)``, ``tip(q)``, ``tip_placement(q)``, ``rnea(q, v, a)``, ``aba(q, v, tau)``,
    ``energy(q, v)`` and ``terms(q, v)``. Units are SI: q in m and rad (model order, see
    :attr:`joint_names`), v in m/s and rad/s, tau in N and N m.

    Each accepts one state (vectors of shape (nq,)) or a batch (shape (N, nq)); a batch returns
    arrays with a leading axis N. Functions with several outputs return a dict by output name.
    The parametric variant takes ``p=`` (shape (n_parameters,) in :attr:`parameter_names`
    order, or (N, n_parameters) for one set per state); it defaults to the values the model
    was generated with.

    Parameters
    ----------
    folder : str or Path
        A folder written by :func:`oscarm.generate` (or the dynamics a closed-loop kernel
        folder carries).
    """

    def __init__(self, folder: str | Path, *, _manifest: dict | None = None, _lib: ctypes.CDLL | None = None):
        self.folder = Path(folder)
        self.manifest = _manifest if _manifest is not None else read_manifest(self.folder)
        self._lib = _lib if _lib is not None else open_library(self.folder, self.manifest)
        self.joint_names: tuple[str, ...] = tuple(self.manifest["joint_names"])
        self.nq = len(self.joint_names)
        self.parametric: bool = bool(self.manifest["parametric"])
        self.parameter_names: tuple[str, ...] = tuple(self.manifest.get("parameter_names", ()))
        self.default_parameters = np.array(
            [self.manifest["inputs"]["parameters"][n]["value"] for n in self.parameter_names]
        )
        self.signatures: dict[str, Signature] = {}
        for name, spec in self.manifest["functions"].items():
            self.signatures[name] = Signature(
                name=name,
                symbol=spec["symbol"],
                index=spec["index"],
                inputs=tuple((i["name"], tuple(i["shape"])) for i in spec["inputs"]),
                outputs=tuple((o["name"], tuple(o["shape"])) for o in spec["outputs"]),
            )
        self._batch = {"reference": self._lib.oscarm_batch, "fast": self._lib.oscarm_batch_fast}
        for fn in self._batch.values():
            fn.restype = ctypes.c_longlong
            fn.argtypes = BATCH_ARGTYPES
        self._workspaces: dict[str, Workspace] = {}
        self.nthreads = os.cpu_count() or 1

    def __repr__(self) -> str:
        variant = "parametric" if self.parametric else "baked"
        return f"CompiledModel({self.manifest['model']!r}, {variant}, joints={self.joint_names}, folder={str(self.folder)!r})"

    def __getattr__(self, name: str):
        signatures = self.__dict__.get("signatures", {})
        if name in signatures:
            return lambda *args, **kw: self.evaluate(name, *args, **kw)
        raise AttributeError(name)

    def workspace(self, name: str) -> Workspace:
        """A new :class:`Workspace` for lean single-state calls of function ``name``."""
        return Workspace(self._lib, self._signature(name))

    def _signature(self, name: str) -> Signature:
        try:
            return self.signatures[name]
        except KeyError:
            raise OscarmError(f"no compiled function {name!r} (have: {', '.join(self.signatures)})") from None

    def _inputs(self, sig: Signature, args: Sequence, p) -> list[np.ndarray]:
        given = list(args)
        if self.parametric:
            given.append(self.default_parameters if p is None else p)
        elif p is not None:
            raise OscarmError("p= is only accepted by the parametric variant")
        if len(given) != len(sig.inputs):
            expected = ", ".join(n for n, _ in sig.inputs if n != "p")
            raise OscarmError(f"{sig.name} takes ({expected}), got {len(args)} argument(s)")
        arrays = []
        for (iname, (rows, _)), x in zip(sig.inputs, given):
            a = np.asarray(x, dtype=float)
            if a.ndim not in (1, 2) or a.shape[-1] != rows:
                raise OscarmError(
                    f"{sig.name}: {iname} must have shape ({rows},) or (N, {rows}), got {a.shape}"
                )
            # For one state, Python's isfinite over a few floats is 3x faster than numpy's ufunc.
            finite = all(map(math.isfinite, a.ravel().tolist())) if a.size <= 32 else np.isfinite(a).all()
            if not finite:
                raise OscarmError(f"{sig.name}: {iname} has non-finite entries")
            arrays.append(a)
        return arrays

    def evaluate(self, name: str, *args, p=None):
        """Evaluate compiled function ``name`` (the safe style; see the class docstring)."""
        sig = self._signature(name)
        arrays = self._inputs(sig, args, p)
        batched = [a.ndim == 2 for a in arrays]
        if any(batched):
            sizes = {a.shape[0] for a, b in zip(arrays, batched) if b}
            if len(sizes) != 1:
                raise OscarmError(f"{name}: batched inputs differ in length ({sorted(sizes)})")
            n = sizes.pop()
            outs = [np.empty((n, *_out_shape(shape))) for _, shape in sig.outputs]
            self.batch(name, *arrays, out=outs)
        else:
            ws = self._workspaces.get(name)
            if ws is None:
                ws = self._workspaces[name] = self.workspace(name)
            outs = [o[0] if scalar else o.copy() for o, scalar in zip(ws(*arrays), ws._scalar)]
        if len(outs) == 1:
            return outs[0]
        return dict(zip(sig.output_names, outs))

    def batch(self, name: str, *inputs: np.ndarray, out: Sequence[np.ndarray], nthreads: int | None = None,
              path: str = "fast") -> Sequence[np.ndarray]:
        """Evaluate ``name`` for N states in C, writing into ``out`` (the lean batch style).

        ``path="fast"`` (default) evaluates 8 states per AVX-512 vector with code emitted by
        :mod:`oscarm.symbolic.soa`; ``path="reference"`` runs CasADi's generated code one state
        at a time. They agree to rounding (about 1e-15 relative; tested to 1e-13).

        Parameters
        ----------
        name : str
            Function name.
        *inputs : ndarray
            C-contiguous float64 arrays of shape (N, n_k), or (n_k,) for an input shared by all
            states (the parametric ``p``, say). The parametric ``p`` must be passed explicitly.
        out : sequence of ndarray
            One C-contiguous float64 array per output, of shape (N, *output_shape).
        nthreads : int, optional
            Threads to use (default: all cores).
        path : {"fast", "reference"}, default "fast"
            The compiled code path (see above).

        Returns
        -------
        out
        """
        sig = self._signature(name)
        if len(inputs) != len(sig.inputs) or len(out) != len(sig.outputs):
            raise OscarmError(f"{name}: expected {len(sig.inputs)} inputs and {len(sig.outputs)} outputs")
        n = None
        in_ptr = (ctypes.c_void_p * len(inputs))()
        in_stride = (ctypes.c_longlong * len(inputs))()
        for k, ((iname, (rows, cols)), a) in enumerate(zip(sig.inputs, inputs)):
            if a.dtype != np.float64 or not a.flags.c_contiguous:
                raise OscarmError(f"{name}: input {iname} must be C-contiguous float64")
            if a.ndim == 2:
                if n is not None and a.shape[0] != n:
                    raise OscarmError(f"{name}: batched inputs differ in length")
                n = a.shape[0]
                in_stride[k] = rows * cols
            in_ptr[k] = a.ctypes.data
        if n is None:
            n = out[0].shape[0]
        out_ptr = (ctypes.c_void_p * len(out))()
        out_stride = (ctypes.c_longlong * len(out))()
        for k, ((oname, (rows, cols)), o) in enumerate(zip(sig.outputs, out)):
            if o.dtype != np.float64 or not o.flags.c_contiguous or o.size != n * rows * cols:
                raise OscarmError(f"{name}: output {oname} must be C-contiguous float64 of {n}x{rows}x{cols}")
            out_ptr[k] = o.ctypes.data
            out_stride[k] = rows * cols
        if path not in self._batch:
            raise OscarmError(f"unknown batch path {path!r} (fast or reference)")
        failed = self._batch[path](sig.index, n, in_ptr, in_stride, out_ptr, out_stride, nthreads or self.nthreads)
        if failed:
            raise OscarmError(f"{name} failed in the compiled code at state {failed - 1}")
        return out


def load(generated) -> CompiledModel:
    """Load a generated model.

    Parameters
    ----------
    generated : GeneratedModel, str or Path
        The result of :func:`oscarm.generate`, or a folder it wrote.

    Returns
    -------
    CompiledModel
    """
    folder = getattr(generated, "folder", generated)
    return CompiledModel(folder)
