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
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from oscarm.errors import OscarmError

MANIFEST = "manifest.json"
MANIFEST_SCHEMA = 1
LIBRARY = "liboscarm_model.so"
SOURCE = "oscarm_model.c"
FUNCTIONS = "functions.json"


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(folder: str | Path) -> dict:
    """Read and verify a generated folder's manifest.

    Checks that the manifest parses, has the expected schema, names the folder's own hash,
    and that every file it lists exists with the recorded SHA-256.

    Raises
    ------
    OscarmError
        If the folder is missing or corrupt (the message says how to rebuild it).
    """
    folder = Path(folder)
    fix = "run `oscarm generate --force` to rebuild it"
    path = folder / MANIFEST
    if not folder.is_dir():
        raise OscarmError(f"no generated model at {folder}")
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise OscarmError(f"{folder} is corrupt: it has no {MANIFEST}; {fix}") from None
    except (OSError, ValueError) as exc:
        raise OscarmError(f"{folder} is corrupt: {MANIFEST} does not parse ({exc}); {fix}") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != MANIFEST_SCHEMA:
        raise OscarmError(f"{folder} is corrupt: {MANIFEST} has an unknown schema; {fix}")
    for key in ("hash", "files", "functions", "joint_names"):
        if key not in manifest:
            raise OscarmError(f"{folder} is corrupt: {MANIFEST} lacks {key!r}; {fix}")
    if not folder.name.endswith(manifest["hash"]):
        raise OscarmError(f"{folder} is corrupt: its manifest belongs to another build; {fix}")
    for name, digest in manifest["files"].items():
        file = folder / name
        if not file.is_file():
            raise OscarmError(f"{folder} is corrupt: {name} is missing; {fix}")
        if sha256_file(file) != digest:
            raise OscarmError(f"{folder} is corrupt: {name} does not match its checksum; {fix}")
    return manifest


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
        work = getattr(lib, signature.symbol + "_work")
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
        A folder written by :func:`oscarm.symbolic.generate`.
    """

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.manifest = read_manifest(self.folder)
        try:
            self._lib = ctypes.CDLL(str(self.folder / LIBRARY))
        except OSError as exc:
            raise OscarmError(
                f"{self.folder} is corrupt: {LIBRARY} does not load ({exc}); "
                "run `oscarm generate --force` to rebuild it"
            ) from None
        self.joint_names: tuple[str, ...] = tuple(self.manifest["joint_names"])
        self.nq = len(self.joint_names)
        self.parametric: bool = self.manifest["variant"] == "parametric"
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
        failed = self._batch[path](
            sig.index, ctypes.c_longlong(n), in_ptr, in_stride, out_ptr, out_stride,
            ctypes.c_int(nthreads or self.nthreads),
        )
        if failed:
            raise OscarmError(f"{name} failed in the compiled code at state {failed - 1}")
        return out


def load(generated) -> CompiledModel:
    """Load a generated model.

    Parameters
    ----------
    generated : GeneratedModel, str or Path
        The result of :func:`oscarm.symbolic.generate`, or a folder it wrote.

    Returns
    -------
    CompiledModel
    """
    folder = getattr(generated, "folder", generated)
    return CompiledModel(folder)
