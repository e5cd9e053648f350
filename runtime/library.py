"""Load a generated model and call its compiled dynamics from Python with numpy arrays.

No Pinocchio and no CasADi are imported here: a folder under ``generated/`` holds a shared
library of C functions and a manifest describing them, and ctypes calls them.

Two call styles
---------------
*Safe*: ``model.M(q)`` checks shapes, values and the parametric ``p``'s ranges and returns
fresh arrays; ``q`` of shape (nq,) gives one state, shape (N, nq) a batch evaluated in C over
all cores, with outputs of shape (N, ...). It is thread-safe: each thread evaluates single
states in workspaces of its own (a batch allocates its own buffers per call).

*Lean*: ``ws = model.workspace("terms")`` preallocates inputs, outputs and C work arrays;
``ws(q, v)`` copies the inputs and returns the output arrays themselves, which the next call
overwrites. A workspace is not thread-safe: make one per thread. ``model.batch(name, q, v,
out=...)`` is the lean batch: it writes into the arrays you pass. Both check the number and
shapes of the arrays (a wrong one would be read or written past its end), not their values.
"""

from __future__ import annotations

import ctypes
import functools
import math
import os
import threading
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path
from typing import Sequence

import numpy as np

from oscarm.checks import KIND_RANGES, in_kind_range, nearest, thread_count
from oscarm.errors import FileProblem, InternalError, InvalidType, InvalidValue, OscarmError
from oscarm.machine import ISA_MACROS, cpu_flags, cpu_name, missing_features
from oscarm.manifest import DIGEST_SYMBOL, LIBRARY, library_digest, read_manifest, rebuild_hint

_LL, _VP = ctypes.c_longlong, ctypes.c_void_p
#: ctypes signature of the batch drivers oscarm_batch and oscarm_batch_fast (templates/batch.c).
BATCH_ARGTYPES = (ctypes.c_int, _LL, _VP, _VP, _VP, _VP, ctypes.c_int)


def open_library(folder: Path, manifest: dict) -> ctypes.CDLL:
    """Load a generated folder's shared library, after checking this CPU can run it, and
    check that the library was generated for this manifest.

    The library was compiled for the build machine's resolved ``-march=native`` (or
    ``-march=$OSCARM_MARCH``, :data:`oscarm.runtime.build.ENV_MARCH`); the manifest
    records the instruction-set extensions that target needs, and a CPU without one of them
    would crash on the first such instruction, so it is refused here in one line. Once loaded,
    the library's :data:`oscarm.manifest.DIGEST_SYMBOL` must return the manifest's
    :func:`oscarm.manifest.library_digest`: a manifest edited after the build (joint names,
    default parameters, shapes the runtime sizes its buffers by), even re-sealed, is refused.

    Parameters
    ----------
    folder : Path
        The generated folder (dynamics or closed-loop kernel).
    manifest : dict
        Its manifest, as :func:`oscarm.manifest.read_manifest` returned it.

    Returns
    -------
    ctypes.CDLL
    """
    build = manifest.get("build", {})
    missing = missing_features(build.get("target_features", ()))
    if missing:
        offered = sorted(cpu_flags() & set(ISA_MACROS.values()))
        raise FileProblem(
            f"{folder.name} was built for {build.get('target_isa', 'another CPU')}, which needs the CPU features "
            f"{', '.join(build.get('target_features', ()))}; this CPU ({cpu_name()}) offers {', '.join(offered)} and "
            f"lacks {', '.join(missing)}: rebuild it here with oscarm.runtime.build.compile_folder(folder)"
        )
    try:
        lib = ctypes.CDLL(str(folder / LIBRARY))
    except OSError as exc:
        raise FileProblem(f"{folder} is corrupt: {LIBRARY} does not load ({exc}); {rebuild_hint(folder)}") from None
    try:
        answer = getattr(lib, DIGEST_SYMBOL)
    except AttributeError:
        raise FileProblem(f"{folder} is corrupt or from another oscarm: {LIBRARY} has no {DIGEST_SYMBOL}; "
                          f"{rebuild_hint(folder)}") from None
    answer.restype, answer.argtypes = ctypes.c_char_p, ()
    if answer() != library_digest(manifest).encode():
        raise FileProblem(f"{folder} is corrupt or was edited: its manifest.json is not the one {LIBRARY} was "
                          f"generated for; {rebuild_hint(folder)}")
    return lib


@dataclass(frozen=True)
class Signature:
    """Inputs and outputs of one compiled function: names and shapes (rows, cols)."""

    name: str
    symbol: str
    index: int
    inputs: tuple[tuple[str, tuple[int, int]], ...]
    outputs: tuple[tuple[str, tuple[int, int]], ...]
    #: Whether the folder has the function's 8-lane emitted code (the fast batch path).
    fast: bool = True

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.outputs)


def _describe(x) -> str:
    """An input's shape for a message, or its type where it has none."""
    try:
        return str(np.shape(x))
    except (TypeError, ValueError):
        return type(x).__name__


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

    ``ws(*inputs)`` takes exactly the function's inputs, each of its length (a vector of
    shape (n_k,), or a sequence of n_k numbers); anything else is refused in one line (numpy
    would broadcast a (1,) array into the buffer). Values are not checked: that is the safe
    style's job.

    One workspace is one set of buffers: two threads calling it at once overwrite each other's
    inputs, outputs and C work arrays. Make one per thread (the safe style does).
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
        self._n_in = len(self.inputs)
        self._sizes = tuple(r * c for _, (r, c) in signature.inputs)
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
        # The call is repeated from run() rather than delegated: one Python call less on a ~1 us
        # path. The checks cost a len() per input; a wrong count, a length numpy would broadcast,
        # or what numpy cannot copy (a (3, 1) array, a string) take the slow path to the message.
        if len(inputs) != self._n_in:
            raise self._refusal(inputs)
        try:
            for buf, x, n in zip(self.inputs, inputs, self._sizes):
                if len(x) != n:
                    raise ValueError
                buf[:] = x
        except (TypeError, ValueError):
            raise self._refusal(inputs) from None
        if self._fn(*self._args):
            raise OscarmError(f"{self.signature.name} failed in the compiled code")
        return self.outputs

    def _unchecked(self, inputs: Sequence[np.ndarray]) -> tuple[np.ndarray, ...]:
        """``self(*inputs)`` for inputs already checked (the safe style's one-state path)."""
        for buf, x in zip(self.inputs, inputs):
            buf[:] = x
        if self._fn(*self._args):
            raise OscarmError(f"{self.signature.name} failed in the compiled code")
        return self.outputs

    def _refusal(self, inputs: Sequence) -> InvalidValue:
        """The one-line error for inputs of the wrong number or shape."""
        wanted = ", ".join(f"{name} ({n},)" for (name, _), n in zip(self.signature.inputs, self._sizes))
        got = ", ".join(map(_describe, inputs))
        return InvalidValue(f"{self.signature.name} workspace takes {self._n_in} input(s) [{wanted}], got "
                            f"{len(inputs)} [{got}]")


class CompiledModel:
    """The compiled dynamics of one generated model variant.

    Every term of :data:`oscarm.symbolic.SIGNATURES` is a method of the same name taking numpy
    arrays: ``M(q)``, ``nle(q, v)``, ``g(q)``, ``C(q, v)``, ``K()``, ``D()``, ``J(q)``,
    ``Jdot(q, v)``, ``Jdotv(q, v)``, ``tip(q)``, ``tip_placement(q)``, ``rnea(q, v, a)``, ``aba(q, v, tau)``,
    ``energy(q, v)`` and ``terms(q, v)``. Units are SI: q in m and rad (model order, see
    :attr:`joint_names`), v in m/s and rad/s, tau in N and N m.

    Each accepts one state (vectors of shape (nq,)) or a batch (shape (N, nq)); a batch returns
    arrays with a leading axis N. Functions with several outputs return a dict by output name.
    The parametric variant takes ``p=`` (shape (n_parameters,) in :attr:`parameter_names`
    order, or (N, n_parameters) for one set per state); it defaults to the values the model
    was generated with. A ``p`` given is checked like a parameter file's values: finite, and
    each in the range of its kind (:data:`oscarm.checks.KIND_RANGES`: a mass, length or range
    > 0, a stiffness, damping or gravity >= 0).

    These calls are thread-safe: one state is evaluated in a :class:`Workspace` of the calling
    thread's own, a batch in buffers of its own.

    Parameters
    ----------
    folder : str or Path
        A folder written by :func:`oscarm.generate` (or the dynamics a closed-loop kernel
        folder carries).

    Attributes
    ----------
    nthreads : int
        Threads of a batch (default: all cores), 1 to :func:`oscarm.checks.max_threads`.
    """

    def __init__(self, folder: str | Path, *, _manifest: dict | None = None, _lib: ctypes.CDLL | None = None):
        self.folder = Path(folder)
        self.manifest = _manifest if _manifest is not None else read_manifest(self.folder)
        self._lib = _lib if _lib is not None else open_library(self.folder, self.manifest)
        self.joint_names: tuple[str, ...] = tuple(self.manifest["joint_names"])
        self.nq = len(self.joint_names)
        self.parametric: bool = bool(self.manifest["parametric"])
        self.parameter_names: tuple[str, ...] = tuple(self.manifest.get("parameter_names", ()))
        recorded = self.manifest["inputs"]["parameters"]
        self.default_parameters = np.array([recorded[n]["value"] for n in self.parameter_names])
        #: Each parameter's kind (the manifest records it), for the range check of a given p.
        self.parameter_kinds: tuple[str, ...] = tuple(recorded[n].get("kind", "") for n in self.parameter_names)
        # The range check of one p at a fraction of the call's cost: a p whose every entry
        # exceeds every bound (the usual one) passes with one min() (in _inputs); else the
        # entries are grouped by their kind's bound and each group's minimum compared (lists of
        # floats, not numpy, at this size).
        groups: dict[tuple[float, bool], list[int]] = {}
        for i, kind in enumerate(self.parameter_kinds):
            if kind in KIND_RANGES:
                groups.setdefault(KIND_RANGES[kind], []).append(i)
        self._p_groups = tuple((itemgetter(*idx, idx[0]), np.array(idx), lower, inclusive)
                               for (lower, inclusive), idx in groups.items())
        self._p_floor = max((lower for lower, _ in groups), default=0.0)
        self.signatures: dict[str, Signature] = {}
        for name, spec in self.manifest["functions"].items():
            self.signatures[name] = Signature(
                name=name,
                symbol=spec["symbol"],
                index=spec["index"],
                inputs=tuple((i["name"], tuple(i["shape"])) for i in spec["inputs"]),
                outputs=tuple((o["name"], tuple(o["shape"])) for o in spec["outputs"]),
                fast=bool(spec.get("fast", True)),
            )
        self._batch = {"reference": self._lib.oscarm_batch, "fast": self._lib.oscarm_batch_fast}
        for fn in self._batch.values():
            fn.restype = ctypes.c_longlong
            fn.argtypes = BATCH_ARGTYPES
        # One-state calls of the safe style run in workspaces of the calling thread's own: a
        # shared one would let two threads overwrite each other's inputs, outputs and work arrays.
        self._local = threading.local()
        self.nthreads = os.cpu_count() or 1
        # model.M etc. as instance attributes: found by the ordinary lookup, not __getattr__
        # after a failed one (which costs about 2 us, as much as the compiled M itself).
        for name in self.signatures:
            if not hasattr(type(self), name) and name not in self.__dict__:
                self.__dict__[name] = functools.partial(self.evaluate, name)

    def __repr__(self) -> str:
        variant = "parametric" if self.parametric else "baked"
        return f"CompiledModel({self.manifest['model']!r}, {variant}, joints={self.joint_names}, folder={str(self.folder)!r})"

    def __getattr__(self, name: str):
        signatures = self.__dict__.get("signatures", {})
        if name in signatures:
            return lambda *args, **kw: self.evaluate(name, *args, **kw)
        raise AttributeError(name)

    def workspace(self, name: str) -> Workspace:
        """A new :class:`Workspace` for lean single-state calls of function ``name`` (one per thread)."""
        return Workspace(self._lib, self._signature(name))

    def _signature(self, name: str) -> Signature:
        try:
            return self.signatures[name]
        except (KeyError, TypeError):
            raise InvalidValue(f"no compiled function {name!r}{nearest(name, self.signatures)} "
                               f"(have: {', '.join(self.signatures)})") from None

    def _thread_workspace(self, name: str) -> Workspace:
        """The calling thread's workspace of ``name``, made on its first call."""
        spaces = getattr(self._local, "spaces", None)
        if spaces is None:
            spaces = self._local.spaces = {}
        ws = spaces[name] = self.workspace(name)
        return ws

    def _inputs(self, sig: Signature, args: Sequence, p) -> list[np.ndarray]:
        given = list(args)
        if self.parametric:
            given.append(self.default_parameters if p is None else p)
        elif p is not None:
            raise InvalidValue(f"{sig.name}: p= is only accepted by the parametric variant")
        if len(given) != len(sig.inputs):
            expected = ", ".join(n for n, _ in sig.inputs if n != "p")
            raise InvalidValue(f"{sig.name} takes ({expected}), got {len(args)} argument(s)")
        arrays = []
        for (iname, (rows, _)), x in zip(sig.inputs, given):
            try:
                a = x if isinstance(x, np.ndarray) else np.asarray(x)
                # Real numbers only: numpy would read "0.5" as 0.5, True as 1 and drop an imaginary part.
                if a.dtype.kind not in "fiu":
                    raise TypeError
                a = np.asarray(a, dtype=float)
            except (TypeError, ValueError):
                raise InvalidType(f"{sig.name}: {iname} must be an array of real numbers (got "
                                  f"{a.dtype if isinstance(x, np.ndarray) else type(x).__name__})") from None
            if a.ndim not in (1, 2) or a.shape[-1] != rows:
                raise InvalidValue(
                    f"{sig.name}: {iname} must have shape ({rows},) or (N, {rows}), got {a.shape}"
                )
            # For one state, Python's isfinite over a few floats is 3x faster than numpy's ufunc.
            if a.size <= 32:
                values = a.ravel().tolist()
                if not all(map(math.isfinite, values)):
                    raise InvalidValue(f"{sig.name}: {iname} has non-finite entries")
            else:
                values = None
                if not np.isfinite(a).all():
                    raise InvalidValue(f"{sig.name}: {iname} has non-finite entries")
            arrays.append(a)
        if p is not None and self._p_groups:  # p is the last input; the defaults need no check
            a = arrays[-1]
            # The usual p, every entry above every bound, passes with one min() (inlined: a call
            # less); anything else gets the full check.
            if values is None or a.ndim != 1 or not min(values) > self._p_floor:
                self._check_ranges(sig.name, a, values if a.ndim == 1 else None)
        return arrays

    def _check_ranges(self, name: str, p: np.ndarray, values: list[float] | None) -> None:
        """Refuse a parameter vector (or batch of them) with an entry outside its kind's range.

        ``values``: ``p.tolist()`` of a single vector, if already made (the fast path), else None.
        """
        if p.size == 0:
            return
        for pick, idx, lower, inclusive in self._p_groups:
            # pick(values) is a tuple of the group's entries (the first one repeated: itemgetter
            # of one index would return a bare float).
            low = min(pick(values)) if values is not None else float(p[..., idx].min())
            if low < lower or (low == lower and not inclusive):
                for k, row in enumerate(np.atleast_2d(p)):
                    at = f"{k}, " if p.ndim == 2 else ""  # the state of a batch
                    for i, kind in enumerate(self.parameter_kinds):
                        in_kind_range(float(row[i]), kind, f"{name}: p[{at}{self.parameter_names[i]}]")
                raise InternalError(f"{name}: p was out of range, but no entry was found")  # pragma: no cover

    def evaluate(self, name: str, *args, p=None):
        """Evaluate compiled function ``name`` (the safe style; see the class docstring)."""
        sig = self._signature(name)
        arrays = self._inputs(sig, args, p)
        batched = [a.ndim == 2 for a in arrays]
        if any(batched):
            sizes = {a.shape[0] for a, b in zip(arrays, batched) if b}
            if len(sizes) != 1:
                raise InvalidValue(f"{name}: batched inputs differ in length ({sorted(sizes)})")
            n = sizes.pop()
            outs = [np.empty((n, *_out_shape(shape))) for _, shape in sig.outputs]
            self.batch(name, *(np.ascontiguousarray(a) for a in arrays), out=outs)
        else:
            try:
                ws = self._local.spaces[name]
            except (AttributeError, KeyError):
                ws = self._thread_workspace(name)
            outs = [o[0] if scalar else o.copy() for o, scalar in zip(ws._unchecked(arrays), ws._scalar)]
        if len(outs) == 1:
            return outs[0]
        return dict(zip(sig.output_names, outs))

    def batch(self, name: str, *inputs: np.ndarray, out: Sequence[np.ndarray], nthreads: int | None = None,
              path: str | None = None) -> Sequence[np.ndarray]:
        """Evaluate ``name`` for N states in C, writing into ``out`` (the lean batch style).

        ``path="fast"`` evaluates 8 states per AVX-512 vector with code emitted by
        :mod:`oscarm.symbolic.soa`; ``path="reference"`` runs CasADi's generated code one state
        at a time. They agree to rounding (about 1e-15 relative; tested to 1e-13). A
        closed-loop kernel's start-state functions have the reference path alone
        (:attr:`Signature.fast`).

        The number of arrays and each one's type, layout and size are checked (the C code
        reads and writes exactly what the signature says); their values are not.

        Parameters
        ----------
        name : str
            Function name.
        *inputs : ndarray
            C-contiguous float64 arrays of shape (N, n_k), or (n_k,) for an input shared by all
            states (the parametric ``p``, say), n_k being input k's size (rows x cols of its
            signature). The parametric ``p`` must be passed explicitly.
        out : sequence of ndarray
            One C-contiguous, writeable float64 array per output, of shape (N, *output_shape)
            (any shape of N x rows x cols elements).
        nthreads : int, optional
            Threads to use, 1 to :func:`oscarm.checks.max_threads` (default:
            :attr:`nthreads`, all cores).
        path : {"fast", "reference"}, optional
            The compiled code path (see above); default "fast" where the function has it, else
            "reference".

        Returns
        -------
        out

        Raises
        ------
        InvalidValue
            For a wrong number of arrays, a wrong size, batched inputs of different N, a
            non-contiguous array, or nthreads out of range.
        InvalidType
            For an array that is not a float64 numpy array, or an nthreads that is not an integer.
        """
        sig = self._signature(name)
        if isinstance(out, np.ndarray) or not isinstance(out, (list, tuple)):
            raise InvalidType(f"{name}: out is a list or tuple of {len(sig.outputs)} output array(s) "
                              f"({', '.join(sig.output_names)}), got {type(out).__name__}")
        if len(inputs) != len(sig.inputs) or len(out) != len(sig.outputs):
            raise InvalidValue(f"{name}: expected {len(sig.inputs)} inputs and {len(sig.outputs)} outputs, got "
                               f"{len(inputs)} and {len(out)}")
        if path is None:
            path = "fast" if sig.fast else "reference"
        if path not in self._batch:
            raise InvalidValue(f"unknown batch path {path!r} (fast or reference)")
        if path == "fast" and not sig.fast:
            raise InvalidValue(f"{name}: this folder has no fast batch path for it (a closed-loop kernel's "
                               f"start-state functions run CasADi's code: path='reference')")
        threads = thread_count(self.nthreads if nthreads is None else nthreads)
        n = None
        in_ptr = (ctypes.c_void_p * len(inputs))()
        in_stride = (ctypes.c_longlong * len(inputs))()
        for k, ((iname, (rows, cols)), a) in enumerate(zip(sig.inputs, inputs)):
            _check_array(name, f"input {iname}", a)
            size = rows * cols
            if a.ndim == 2 and a.shape[1] == size:
                if n is not None and a.shape[0] != n:
                    raise InvalidValue(f"{name}: batched inputs differ in length ({n} and {a.shape[0]})")
                n = a.shape[0]
                in_stride[k] = size
            elif not (a.ndim == 1 and a.shape[0] == size):
                raise InvalidValue(f"{name}: input {iname} must have shape (N, {size}) or ({size},) (shared by "
                                   f"all states), got {a.shape}")
            in_ptr[k] = a.ctypes.data
        if n is None:
            first = out[0] if out else None
            if not isinstance(first, np.ndarray) or first.ndim == 0:
                raise InvalidValue(f"{name}: no batched input; the outputs, of shape (N, ...), set N")
            n = first.shape[0]
        out_ptr = (ctypes.c_void_p * len(out))()
        out_stride = (ctypes.c_longlong * len(out))()
        for k, ((oname, (rows, cols)), o) in enumerate(zip(sig.outputs, out)):
            _check_array(name, f"output {oname}", o)
            if o.size != n * rows * cols:
                raise InvalidValue(f"{name}: output {oname} must have N x {rows} x {cols} elements with N = {n}, "
                                   f"got shape {o.shape}")
            if not o.flags.writeable:
                raise InvalidValue(f"{name}: output {oname} is read-only")
            out_ptr[k] = o.ctypes.data
            out_stride[k] = rows * cols
        failed = self._batch[path](sig.index, n, in_ptr, in_stride, out_ptr, out_stride, threads)
        if failed:
            raise OscarmError(f"{name} failed in the compiled code at state {failed - 1}")
        return out


def _check_array(name: str, what: str, a) -> None:
    """Refuse what the C code cannot read as a flat float64 buffer."""
    if not isinstance(a, np.ndarray) or a.dtype != np.float64:
        raise InvalidType(f"{name}: {what} must be a float64 numpy array (got "
                          f"{a.dtype if isinstance(a, np.ndarray) else type(a).__name__})")
    if not a.flags.c_contiguous:
        raise InvalidValue(f"{name}: {what} must be C-contiguous (np.ascontiguousarray makes it so)")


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
