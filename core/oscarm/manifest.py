"""The generated folder's format: file names, manifest schema, checksums and layouts (neutral).

Every stage agrees on what a generated folder holds through this module alone: the symbolic
stage writes it, the runtime reads it, and neither imports the other. A folder is
self-describing: ``manifest.json`` records the inputs the code was generated from, the
signature of every compiled function, the SHA-256 of every file, the target the library was
built for and, for a closed-loop kernel, every vector layout the runtime needs (state, inputs,
observations, metrics), so it can be run on another machine with nothing but numpy.

A manifest cannot be edited unnoticed: ``manifest_sha256`` is the SHA-256 of the rest of it
(:func:`manifest_sha256`), and the library carries, compiled in, the digest of everything in
it that is known before the build (:func:`library_digest`, returned by the C function
:data:`DIGEST_SYMBOL`), so a manifest edited and re-sealed still disagrees with its library.
A folder is used only when both match (:func:`read_manifest`, and
:func:`oscarm.runtime.library.open_library` for the library's own answer).

A :class:`Layout` names consecutive blocks of a flat float64 vector. The closed loop's layouts
are defined here once (:func:`state_layout`, :func:`observation_layout`, ...): the symbolic
stage slices its symbols with them and writes their offsets into the generated C, the manifest
records them, and the runtime reads them back from the manifest.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from oscarm.errors import FileProblem, InternalError, InvalidValue, MissingFile

MANIFEST = "manifest.json"
#: Version of the manifest's format; a folder of another schema is rebuilt, never guessed at.
#: 3: ``manifest_sha256`` and the library's compiled-in digest. 4: ``source_hash`` and
#: ``build_key`` (a folder's sources built elsewhere, :func:`source_hash`, :func:`build_key`).
MANIFEST_SCHEMA = 4
LIBRARY = "liboscarm_model.so"
SOURCE = "oscarm_model.c"
FUNCTIONS = "functions.json"
#: The files every build writes: a manifest whose ``files`` lacks one of them is refused (an
#: empty ``files`` would otherwise switch every checksum off).
REQUIRED_FILES = (SOURCE, LIBRARY, FUNCTIONS)
#: The files a folder's library is built from: what travels to a machine that builds it.
SOURCE_FILES = (SOURCE, FUNCTIONS)
#: The fields of a build record that decide what the compiled library is: who compiled it, with
#: which flags, for which resolved target (the timing and the compiler's path do not).
BUILD_KEY_FIELDS = ("compiler_version", "flags", "libs", "target_isa", "target_features")
#: A generated source that compiles as several units in parallel says so on its first line
#: (``#define OSCARM_UNITS <n>``); each part is guarded by ``OSCARM_UNIT`` (:func:`unit_part`).
UNITS_MACRO = "OSCARM_UNITS"
_UNITS_LINE = re.compile(rb"#define OSCARM_UNITS ([1-9][0-9]?)\s")
#: The C function of every generated library that returns :func:`library_digest` of its manifest.
DIGEST_SYMBOL = "oscarm_manifest_digest"
#: Top-level manifest fields the library's digest leaves out: what is only known after the build
#: (the files' checksums, the timing, the ``build`` record, which
#: :func:`oscarm.runtime.build.compile_folder` rewrites when it rebuilds the library on another
#: machine) and the seal itself.
UNSIGNED = ("files", "created", "build_seconds", "build", "build_key", "source_hash", "manifest_sha256")
#: The rebuild hint of a corrupt folder whose kind is not known (:func:`rebuild_hint` names the
#: one command for a folder it recognises).
REBUILD_HINT = ("rebuild it with `oscarm generate --force` (dynamics; add --parametric for the parametric variant) "
                "or `oscarm generate --closed-loop --force` with the experiment's options (a closed-loop kernel), "
                "or delete the folder: the next use rebuilds it")
#: A generated folder's name: ``<model>-<label>-<16 hex digits>`` (oscarm.generation), or, for
#: a folder built from another machine's sources (a cluster worker's,
#: :func:`oscarm.runtime.build.build_source`), ``<model>-<label>-<source_hash>-<build key id>``.
FOLDER_NAME = re.compile(r".+?-(?P<label>loop-baked|loop|parametric|baked)-[0-9a-f]{16}(?P<built>-[0-9a-f]{16})?\Z")
#: What rebuilds each kind of folder, from the command line and from Python. A kernel is rebuilt
#: by the experiment options it was made for (they set its hash); `oscarm generate --closed-loop`
#: builds the variant a simulation would (baked where the model is not affine in its parameters).
_LOOP_HINT = ("rebuild it with `oscarm generate --closed-loop --force` and the --params and experiment options "
              "(--config, --mode, --delay, --reference-path, ...) it was generated for ({python} from Python), or "
              "delete the folder: the next simulation rebuilds it")
_HINTS = {
    "baked": "rebuild it with `oscarm generate --force` and the --params/--set it was generated from "
             "(`oscarm.generate(..., force=True)` from Python), or delete the folder",
    "parametric": "rebuild it with `oscarm generate --parametric --force` and the --params it was generated from "
                  "(`oscarm.generate(..., parametric=True, force=True)` from Python), or delete the folder",
    "loop": _LOOP_HINT.format(python="`Simulator(..., force=True)`"),
    # A baked kernel of a model affine in its parameters was asked for by name, which only Python can.
    "loop-baked": _LOOP_HINT.format(python="`Simulator(..., variant='baked', force=True)`, the one way for a model "
                                           "affine in its parameters,"),
}


def rebuild_hint(folder: str | Path) -> str:
    """How to rebuild the generated folder ``folder``, told by its name (not by its manifest,
    which may be the corrupt part): one clause for the end of an error message."""
    match = FOLDER_NAME.match(Path(folder).name)
    if match and match["built"]:
        return "delete the folder: the next study that needs it builds it again from the client's sources"
    return _HINTS[match["label"]] if match else REBUILD_HINT


def canonical_json(data) -> bytes:
    """``data`` as the canonical JSON the digests hash: keys sorted, no spaces.

    The data goes through one JSON round trip first, so a dict built in Python (tuples,
    integer keys) and the same manifest read back from its file hash alike.
    """
    plain = json.loads(json.dumps(data))
    return json.dumps(plain, sort_keys=True, separators=(",", ":")).encode()


def manifest_sha256(manifest: dict) -> str:
    """SHA-256 of the manifest's canonical JSON without its ``manifest_sha256`` field (the seal
    :func:`oscarm.runtime.build.write_manifest` writes)."""
    return hashlib.sha256(canonical_json({k: v for k, v in manifest.items() if k != "manifest_sha256"})).hexdigest()


def library_digest(manifest: dict) -> str:
    """SHA-256 of the manifest's canonical JSON without the :data:`UNSIGNED` fields.

    Everything it covers is known before the C is compiled, so the generator compiles it into
    the library (:data:`DIGEST_SYMBOL`): a manifest edited and re-sealed no longer matches it.
    """
    return hashlib.sha256(canonical_json({k: v for k, v in manifest.items() if k not in UNSIGNED})).hexdigest()


def source_hash(manifest: dict) -> str:
    """The identity of a folder's sources: 16 hex digits of the SHA-256 of its
    :func:`library_digest` (the semantic fields) and the checksums of :data:`SOURCE_FILES`.

    The same wherever the sources are built: the build record is not in it, so a worker that
    compiles the client's sources with its own compiler keeps the client's ``source_hash``.
    """
    files = manifest.get("files") if isinstance(manifest.get("files"), dict) else {}
    return hashlib.sha256(canonical_json({"digest": library_digest(manifest),
                                          "sources": {n: files.get(n) for n in SOURCE_FILES}})).hexdigest()[:16]


def build_key(build: dict) -> dict:
    """The :data:`BUILD_KEY_FIELDS` of a build record (or of a compiler identity): what makes two
    libraries of the same sources the same bytes of machine code."""
    return {k: build.get(k) if isinstance(build, dict) else None for k in BUILD_KEY_FIELDS}


def build_key_id(key: dict) -> str:
    """16 hex digits of the SHA-256 of a :func:`build_key`, as a folder name carries it."""
    return hashlib.sha256(canonical_json(key)).hexdigest()[:16]


def unit_part(text: str, unit: int) -> str:
    """C that unit ``unit`` of a source compiled as several compiles (``-DOSCARM_UNIT=<unit>``),
    and that is always compiled when the source compiles whole (no ``OSCARM_UNIT``)."""
    return f"#if !defined(OSCARM_UNIT) || OSCARM_UNIT == {unit}\n{text}\n#endif /* unit {unit} */\n"


def source_units(source: Path) -> int:
    """The compilation units a generated source declares on its first line (1 if it declares none)."""
    with open(source, "rb") as fh:
        match = _UNITS_LINE.match(fh.readline())
    return int(match[1]) if match else 1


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

    Checks that the manifest parses, has this schema, matches its ``manifest_sha256``, names the
    folder's own hash, lists every file of :data:`REQUIRED_FILES`, and that every file it lists
    exists with the recorded SHA-256 (or only those in ``verify_files``); the source and the
    library, when checked, must carry the manifest's :func:`library_digest`.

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
    MissingFile
        If there is no folder.
    OscarmError
        If the folder is corrupt or its manifest was edited (the message names the command
        that rebuilds it, :func:`rebuild_hint`).
    """
    folder = Path(folder)
    path = folder / MANIFEST
    if not folder.is_dir():
        raise MissingFile(f"no generated folder at {folder}")
    hint = rebuild_hint(folder)
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileProblem(f"{folder} is corrupt: it has no {MANIFEST}; {hint}") from None
    except (OSError, ValueError) as exc:
        raise FileProblem(f"{folder} is corrupt: {MANIFEST} does not parse ({exc}); {hint}") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != MANIFEST_SCHEMA:
        raise FileProblem(f"{folder} is corrupt or from another oscarm: {MANIFEST} has an unknown schema; {hint}")
    if manifest.get("manifest_sha256") != manifest_sha256(manifest):
        raise FileProblem(f"{folder} is corrupt or was edited: {MANIFEST} does not match its manifest_sha256; {hint}")
    for key in ("hash", "files", "functions", "joint_names", "parametric", "build", "source_hash", "build_key"):
        if key not in manifest:
            raise FileProblem(f"{folder} is corrupt: {MANIFEST} lacks {key!r}; {hint}")
    files = manifest["files"]
    unlisted = [n for n in REQUIRED_FILES if not isinstance(files, dict) or not isinstance(files.get(n), str)]
    if unlisted:
        raise FileProblem(f"{folder} is corrupt or was edited: {MANIFEST} lists no checksum of {unlisted[0]}; {hint}")
    # Files of the folder itself: a listed path elsewhere ("../x") would have it hash any file.
    foreign = [n for n in files if not isinstance(n, str) or Path(n).name != n or n.startswith(".")]
    if foreign:
        raise FileProblem(f"{folder} is corrupt or was edited: {MANIFEST} lists {foreign[0]!r}, not a file of the "
                          f"folder; {hint}")
    if not isinstance(manifest["build"], dict):
        raise FileProblem(f"{folder} is corrupt or was edited: {MANIFEST} has no build record; {hint}")
    if manifest["source_hash"] != source_hash(manifest) or manifest["build_key"] != build_key(manifest["build"]):
        raise FileProblem(f"{folder} is corrupt or was edited: its source_hash or build_key does not match the rest "
                          f"of {MANIFEST}; {hint}")
    # The folder's own name: <model>-<label>-<hash>, or, built from another machine's sources,
    # <model>-<label>-<source_hash>-<build key id>.
    built = f"{manifest['source_hash']}-{build_key_id(manifest['build_key'])}"
    if not isinstance(manifest["hash"], str) or not folder.name.endswith((f"-{manifest['hash']}", f"-{built}")):
        raise FileProblem(f"{folder} is corrupt: its manifest belongs to another build; {hint}")
    digest = library_digest(manifest).encode()
    for name in (files if verify_files is None else list(verify_files)):
        file = folder / name
        if files.get(name) is None or not file.is_file():
            raise FileProblem(f"{folder} is corrupt: {name} is missing; {hint}")
        if name in (SOURCE, LIBRARY):
            # Read whole: the same bytes are hashed and searched for the compiled-in digest.
            data = file.read_bytes()
            actual = hashlib.sha256(data).hexdigest()
        else:
            data, actual = b"", sha256_file(file)
        if actual != files[name]:
            raise FileProblem(f"{folder} is corrupt: {name} does not match its checksum; {hint}")
        if name in (SOURCE, LIBRARY) and digest not in data:
            raise FileProblem(f"{folder} is corrupt or was edited: {name} was built from another manifest; {hint}")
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
            raise InternalError(f"layout block names repeat: {names}")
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
            raise InvalidValue(f"no block {name!r} in layout ({', '.join(self.names)})") from None

    def to_json(self) -> list[list]:
        """``[[name, size], ...]``, as the manifest stores it."""
        return [[name, size] for name, size in self.blocks]

    @classmethod
    def from_json(cls, data) -> "Layout":
        """The inverse of :meth:`to_json`."""
        try:
            return cls(tuple((str(name), int(size)) for name, size in data))
        except (TypeError, ValueError):
            raise FileProblem(f"a layout in the manifest does not parse ({data!r}); {REBUILD_HINT}") from None


#: The closed-loop step's inputs after the state s and the time t, in the order of the C
#: drivers' input array (``in[j]``). Every layout below is one of them or an output.
LOOP_INPUTS = ("w", "exc", "gains", "p_plant", "p_ctrl", "ref", "cfg")
#: The first inputs are streamed (a value per sample, or per sub-step for ``exc``); the drivers
#: refresh them as they go and hoist what depends on the others alone.
STREAMED_INPUTS = 2
#: The streamed excitation's channels per base joint at one time: a force on the joint (N, N m),
#: its spring's anchor and the anchor's rate (m, m/s; rad, rad/s).
EXCITATION_CHANNELS = ("force", "anchor", "anchor_rate")

#: Numeric options of the loop, in the order of the ``cfg`` input (one value each, but
#: ``torque_limit``: one per actuator, and ``x_eq`` and ``base_bound``: one per base joint).
CFG = ("dt", "dls_damping", "dls_threshold", "null_space_gain", "base_damping_gain", "quantization", "torque_limit",
       "disturbance_amplitude", "disturbance_time", "disturbance_frequency", "impulse_width",
       "x_eq", "base_bound")

#: The metrics per task axis (a block of m values each in the metrics vector).
METRIC_AXIS = ("rms", "settling_time", "overshoot", "steady_state_error")

#: Why a design diverged, as the observation's ``bad`` entry and the metric
#: ``diverged_reason`` encode it: not at all, a non-finite state, coordinate i beyond its limits
#: (DIVERGED_JOINT + i), or base joint k beyond its bound (:func:`base_bound_code`).
DIVERGED_NONE, DIVERGED_NAN, DIVERGED_JOINT = 0, 1, 3


def base_bound_code(nq: int, k: int) -> int:
    """The ``bad`` code of base joint k (in the base's order) beyond its ``base_bound``."""
    return DIVERGED_JOINT + nq + k


def state_layout(nq: int, m: int, delayed: bool) -> Layout:
    """The loop state: q, v, the integral of the error eps (Eq. 18), the ZN filter state yf,
    and, with a one-sample delay, the previous sample's measurement."""
    extra = nq if delayed else 0
    return Layout.of(("q", nq), ("v", nq), ("eps", m), ("yf", m), ("q_prev", extra), ("v_prev", extra))


def noise_layout(nq: int) -> Layout:
    """Measurement noise of one sample: on q, then on v."""
    return Layout.of(("on_q", nq), ("on_v", nq))


def excitation_layout(nb: int, streamed: bool) -> Layout:
    """A sub-step's excitation: the :data:`EXCITATION_CHANNELS` of every base joint at its start,
    middle and end (RK4's stage times), or nothing when the experiment streams none."""
    size = len(EXCITATION_CHANNELS) * nb if streamed else 0
    return Layout.of(("start", size), ("middle", size), ("end", size))


def gains_layout(m: int, controller: str) -> Layout:
    """One design's outer-loop gains: Kp, Kd, Ki per axis (Eq. 18), or ku, tu, N (Eq. 31)."""
    names = ("ku", "tu", "N") if controller == "zn" else ("Kp", "Kd", "Ki")
    return Layout.of(*((name, m) for name in names))


def reference_layout(m: int, rotation: bool = False) -> Layout:
    """The reference's numbers: the initial task coordinates H0 (0 on a rotational axis), the
    step, the quintic's and circle's, and with rotational task axes the tip's start orientation
    R0 (9 values, row by row), from which those axes are measured."""
    return Layout.of(("H0", m), ("step", m), ("move_time", 1), ("circle_radius", 1), ("circle_period", 1),
                     ("R0", 9 if rotation else 0))


def cfg_layout(nq: int, nb: int = 1) -> Layout:
    """The numeric options of the loop, :data:`CFG`; ``torque_limit`` has one per actuator,
    ``x_eq`` and ``base_bound`` one per base joint."""
    sizes = {"torque_limit": nq, "x_eq": nb, "base_bound": nb}
    return Layout.of(*((name, sizes.get(name, 1)) for name in CFG))


def observation_layout(m: int, nq: int, nb: int = 1) -> Layout:
    """One sample's observation: true tip H, reference Hd, error e, effort tau, base from
    equilibrium per base joint, ``bad`` (why the state is out of bounds, :data:`DIVERGED_JOINT` and after, or
    0), the step-response progress and the 2 %-band flag."""
    return Layout.of(("H", m), ("Hd", m), ("e", m), ("tau", nq), ("base", nb), ("bad", 1), ("progress", m),
                     ("outside", m))


def metrics_layout(m: int, nq: int, nb: int = 1) -> Layout:
    """One design's metrics: :data:`METRIC_AXIS` per axis, base RMS and peak, effort RMS per
    actuator, the divergence flag, time and reason (:data:`DIVERGED_NONE` ...)."""
    return Layout.of(*((name, m) for name in METRIC_AXIS), ("base_rms", nb), ("base_peak", nb), ("effort_rms", nq),
                     ("diverged", 1), ("diverged_at", 1), ("diverged_reason", 1))


def loop_layouts(nq: int, m: int, controller: str, delayed: bool, n_parameters: int, nb: int = 1,
                 rotation: bool = False, streamed: bool = False) -> dict[str, Layout]:
    """Every layout of one closed-loop kernel, by name (as the manifest records them); ``nb``
    base joints; ``rotation``: whether a task axis is rotational; ``streamed``: whether the
    kernel reads a streamed excitation."""
    return {
        "state": state_layout(nq, m, delayed),
        "w": noise_layout(nq),
        "exc": excitation_layout(nb, streamed),
        "gains": gains_layout(m, controller),
        # Empty for a baked kernel, whose parameters are compiled in.
        "p_plant": Layout((("p", n_parameters),)),
        "p_ctrl": Layout((("p", n_parameters),)),
        "ref": reference_layout(m, rotation),
        "cfg": cfg_layout(nq, nb),
        "obs": observation_layout(m, nq, nb),
        "metrics": metrics_layout(m, nq, nb),
    }
