"""The generated folder's format: file names, manifest schema, checksums and layouts (neutral).

Every stage agrees on what a generated folder holds through this module alone: the symbolic
stage writes it, the runtime reads it, and neither imports the other. A folder is
self-describing: ``manifest.json`` records the inputs the code was generated from, the
signature of every compiled function, the SHA-256 of every file, the target the library was
built for and, for a closed-loop kernel, every vector layout the runtime needs (state, inputs,
observations, metrics), so it can be run on another machine with nothing but numpy.

A :class:`Layout` names consecutive blocks of a flat float64 vector. The closed loop's layouts
are defined here once (:func:`state_layout`, :func:`observation_layout`, ...): the symbolic
stage slices its symbols with them and writes their offsets into the generated C, the manifest
records them, and the runtime reads them back from the manifest.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from oscarm.errors import OscarmError

MANIFEST = "manifest.json"
#: Version of the manifest's format; a folder of another schema is rebuilt, never guessed at.
MANIFEST_SCHEMA = 2
LIBRARY = "liboscarm_model.so"
SOURCE = "oscarm_model.c"
FUNCTIONS = "functions.json"
#: The rebuild hint of every corrupt-folder message.
REBUILD_HINT = "run `oscarm generate --force` (with --closed-loop for a kernel) to rebuild it"


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_json(data) -> str:
    """Hex SHA-256 of a JSON-able structure, keys sorted (the content hash of build inputs)."""
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def read_manifest(folder: str | Path, *, verify_files: Iterable[str] | None = None) -> dict:
    """Read and verify a generated folder's manifest.

    Checks that the manifest parses, has this schema, names the folder's own hash, and that
    every file it lists exists with the recorded SHA-256 (or only those in ``verify_files``).

    Parameters
    ----------
    folder : str or Path
        A generated folder.
    verify_files : iterable of str, optional
        Check only these of the manifest's files (default: all). The closed-loop runtime checks
        the library it loads, not the sources it does not read.

    Returns
    -------
    dict
        The manifest.

    Raises
    ------
    OscarmError
        If the folder is missing or corrupt (the message says how to rebuild it).
    """
    folder = Path(folder)
    path = folder / MANIFEST
    if not folder.is_dir():
        raise OscarmError(f"no generated folder at {folder}")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise OscarmError(f"{folder} is corrupt: it has no {MANIFEST}; {REBUILD_HINT}") from None
    except (OSError, ValueError) as exc:
        raise OscarmError(f"{folder} is corrupt: {MANIFEST} does not parse ({exc}); {REBUILD_HINT}") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != MANIFEST_SCHEMA:
        raise OscarmError(f"{folder} is corrupt or from another oscarm: {MANIFEST} has an unknown schema; {REBUILD_HINT}")
    for key in ("hash", "files", "functions", "joint_names", "parametric", "build"):
        if key not in manifest:
            raise OscarmError(f"{folder} is corrupt: {MANIFEST} lacks {key!r}; {REBUILD_HINT}")
    if not folder.name.endswith(manifest["hash"]):
        raise OscarmError(f"{folder} is corrupt: its manifest belongs to another build; {REBUILD_HINT}")
    names = manifest["files"] if verify_files is None else list(verify_files)
    for name in names:
        digest = manifest["files"].get(name)
        file = folder / name
        if digest is None or not file.is_file():
            raise OscarmError(f"{folder} is corrupt: {name} is missing; {REBUILD_HINT}")
        if sha256_file(file) != digest:
            raise OscarmError(f"{folder} is corrupt: {name} does not match its checksum; {REBUILD_HINT}")
    return manifest


@dataclass(frozen=True)
class Layout:
    """Named consecutive blocks of a flat float64 vector.

    Attributes
    ----------
    blocks : tuple of (str, int)
        Block names and sizes, in order.
    """

    blocks: tuple[tuple[str, int], ...]

    @classmethod
    def of(cls, *blocks: tuple[str, int]) -> "Layout":
        """A layout from (name, size) pairs; sizes of 0 are left out."""
        names = [name for name, _ in blocks]
        if len(set(names)) != len(names):
            raise OscarmError(f"layout block names repeat: {names}")
        return cls(tuple((str(name), int(size)) for name, size in blocks if size > 0))

    @property
    def size(self) -> int:
        """Length of the vector."""
        return sum(size for _, size in self.blocks)

    @property
    def names(self) -> tuple[str, ...]:
        """The block names, in order."""
        return tuple(name for name, _ in self.blocks)

    def slices(self) -> dict[str, slice]:
        """Block name -> slice of the vector."""
        out, at = {}, 0
        for name, size in self.blocks:
            out[name] = slice(at, at + size)
            at += size
        return out

    def __getitem__(self, name: str) -> slice:
        try:
            return self.slices()[name]
        except KeyError:
            raise OscarmError(f"no block {name!r} in layout ({', '.join(self.names)})") from None

    def to_json(self) -> list[list]:
        """``[[name, size], ...]``, as the manifest stores it."""
        return [[name, size] for name, size in self.blocks]

    @classmethod
    def from_json(cls, data) -> "Layout":
        """The inverse of :meth:`to_json`."""
        try:
            return cls(tuple((str(name), int(size)) for name, size in data))
        except (TypeError, ValueError):
            raise OscarmError(f"a layout in the manifest does not parse ({data!r}); {REBUILD_HINT}") from None


#: The closed-loop step's inputs after the state s and the time t, in the order of the C
#: drivers' input array (``in[j]``). Every layout below is one of them or an output.
LOOP_INPUTS = ("w", "gains", "p_plant", "p_ctrl", "ref", "cfg")

#: Numeric options of the loop, in the order of the ``cfg`` input (one value each, but
#: ``torque_limit``: one per actuator).
CFG = ("dt", "dls_damping", "dls_threshold", "null_space_gain", "quantization", "torque_limit",
       "disturbance_amplitude", "disturbance_time", "disturbance_frequency", "impulse_width",
       "x_eq", "base_bound")

#: The metrics per task axis (a block of m values each in the metrics vector).
METRIC_AXIS = ("rms", "settling_time", "overshoot", "steady_state_error")

#: Why a design diverged, as the observation's ``bad`` entry and the metric
#: ``diverged_reason`` encode it: not at all, a non-finite state, the base beyond its bound,
#: or coordinate i beyond its limits (DIVERGED_JOINT + i).
DIVERGED_NONE, DIVERGED_NAN, DIVERGED_BASE, DIVERGED_JOINT = 0, 1, 2, 3


def state_layout(nq: int, m: int, delayed: bool) -> Layout:
    """The loop state: q, v, the integral of the error eps (Eq. 18), the ZN filter state yf,
    and, with a one-sample delay, the previous sample's measurement."""
    extra = nq if delayed else 0
    return Layout.of(("q", nq), ("v", nq), ("eps", m), ("yf", m), ("q_prev", extra), ("v_prev", extra))


def noise_layout(nq: int) -> Layout:
    """Measurement noise of one sample: on q, then on v."""
    return Layout.of(("on_q", nq), ("on_v", nq))


def gains_layout(m: int, controller: str) -> Layout:
    """One design's outer-loop gains: Kp, Kd, Ki per axis (Eq. 18), or ku, tu, N (Eq. 31)."""
    names = ("ku", "tu", "N") if controller == "zn" else ("Kp", "Kd", "Ki")
    return Layout.of(*((name, m) for name in names))


def reference_layout(m: int) -> Layout:
    """The reference's numbers: the initial tip H0, the step, and the quintic's and circle's."""
    return Layout.of(("H0", m), ("step", m), ("move_time", 1), ("circle_radius", 1), ("circle_period", 1))


def cfg_layout(nq: int) -> Layout:
    """The numeric options of the loop, :data:`CFG`; ``torque_limit`` has one per actuator."""
    return Layout.of(*((name, nq if name == "torque_limit" else 1) for name in CFG))


def observation_layout(m: int, nq: int) -> Layout:
    """One sample's observation: true tip H, reference Hd, error e, effort tau, base from
    equilibrium, ``bad`` (why the state is out of bounds, :data:`DIVERGED_BASE` and after, or
    0), the step-response progress and the 2 %-band flag."""
    return Layout.of(("H", m), ("Hd", m), ("e", m), ("tau", nq), ("base", 1), ("bad", 1), ("progress", m),
                     ("outside", m))


def metrics_layout(m: int, nq: int) -> Layout:
    """One design's metrics: :data:`METRIC_AXIS` per axis, base RMS and peak, effort RMS per
    actuator, the divergence flag, time and reason (:data:`DIVERGED_NONE` ...)."""
    return Layout.of(*((name, m) for name in METRIC_AXIS), ("base_rms", 1), ("base_peak", 1), ("effort_rms", nq),
                     ("diverged", 1), ("diverged_at", 1), ("diverged_reason", 1))


def loop_layouts(nq: int, m: int, controller: str, delayed: bool, n_parameters: int) -> dict[str, Layout]:
    """Every layout of one closed-loop kernel, by name (as the manifest records them)."""
    return {
        "state": state_layout(nq, m, delayed),
        "w": noise_layout(nq),
        "gains": gains_layout(m, controller),
        # Empty for a baked kernel, whose parameters are compiled in.
        "p_plant": Layout((("p", n_parameters),)),
        "p_ctrl": Layout((("p", n_parameters),)),
        "ref": reference_layout(m),
        "cfg": cfg_layout(nq),
        "obs": observation_layout(m, nq),
        "metrics": metrics_layout(m, nq),
    }
