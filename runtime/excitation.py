"""Base excitation from data: force and anchor time series, anchor sines and a seeded sea state.

The impulse and the sine of Eq. 1 are closed forms the kernel computes itself. The excitations
here reach it as a *stream*: every channel's value at the RK4 stage times i dt/2,
i = 0 .. 2 N T/dt (:func:`excitation_stream`), so a sub-step of dt from t reads the values at
t, t + dt/2 and t + dt. Three channels per base joint, in the base's order
(:data:`oscarm.manifest.EXCITATION_CHANNELS`):

- ``force``: added to the generalised force on the joint, N (N m on a revolute joint);
- ``anchor``, ``anchor_rate``: the spring's anchor x_a and its rate, m and m/s (rad, rad/s):
  the spring and damper act on x - x_a and xdot - xdot_a.

The controller is not told the excitation unless ``excitation_feedforward`` says so (a deck's
motion reference unit): by default it is a disturbance, as a sea is to a real controller.

Kinds (``Experiment.disturbance``):

``force`` / ``anchor``
    A CSV (``disturbance_file``) with the header ``t [s],joint,value [UNIT]`` and one row per
    time and joint: UNIT is N (prismatic) or N*m (revolute) for a force, m or rad for an anchor,
    and a file over joints of both kinds gives both, prismatic first (``N|N*m``, ``m|rad``).
    Each joint's times strictly increase; values between them are interpolated linearly (an
    anchor's rate is its segment's slope); a run beyond a joint's time range is refused.
``anchor-sines``
    x_a = AMP sin(2 pi FREQ t + PHASE) on each named base joint (``anchor_sines``).
``sea``
    Linear (Airy) waves on deep water, omega^2 = g k: 200 components equally spaced on
    [0.3 omega_p, 3 omega_p], omega_p = 2 pi / Tp, amplitudes a_i = sqrt(2 S(omega_i) d_omega),
    phases ``numpy.random.default_rng(sea_seed).uniform(0, 2 pi, 200)``, from a JONSWAP
    (gamma = 3.3) or Pierson-Moskowitz spectrum of significant height Hs and peak period Tp
    (:func:`spectral_density`). At the base (the world origin) the surface elevation is
    eta(t) = sum a_i cos(omega_i t + phi_i) and its slope along the heading d is
    sum a_i k_i sin(omega_i t + phi_i). A prismatic base joint along gravity follows eta (the
    anchor's heave); a revolute base joint about a horizontal axis a follows the tilt of the
    surface's normal about a, -a . (u x grad eta) (u: up, against gravity). Each component then
    passes the joint's response amplitude operator, a gain g and a phase psi (the anchor
    follows g a cos(omega t + phi + psi): a negative psi lags the water) from the parameter
    file's ``[rao.<joint>]`` table (interpolated linearly in omega; it must cover the sea's
    band); without one the anchor moves with the water (gain 1, phase 0: a simplification, a
    hull filters the short waves out). Any other base joint is refused by name.
"""

from __future__ import annotations

import csv
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from oscarm.errors import FileProblem, InvalidValue, file_problem
from oscarm.experiment import Experiment

#: Sea components and their band, in multiples of the peak frequency omega_p.
SEA_COMPONENTS, SEA_BAND = 200, (0.3, 3.0)
#: JONSWAP's peak enhancement and its widths below and above the peak (DNV-RP-C205, 3.5.5).
JONSWAP_GAMMA, JONSWAP_SIGMA = 3.3, (0.07, 0.09)
#: The units a CSV's value column may carry, by kind, for (prismatic, revolute) joints.
CSV_UNITS = {"force": ("N", "N*m"), "anchor": ("m", "rad")}
#: Stage times per chunk when a sea is summed (bounds the memory of the sum to ~16 MB).
_CHUNK = 10_000


@dataclass(frozen=True)
class BaseGeometry:
    """What an excitation needs to know of the base, from the kernel's manifest.

    Attributes
    ----------
    joints : tuple of str
        The base joints, in the parameter file's order.
    revolute : tuple of bool
        Whether each is revolute (else prismatic).
    axes : ndarray, shape (nb, 3)
        Each joint's axis in the world frame at the neutral pose (unit vectors).
    gravity_direction : ndarray, shape (3,)
        Unit vector of gravity in the world frame.
    gravity : float
        Its magnitude, m/s^2 (the sea's dispersion relation).
    rao : dict of str to dict
        The parameter file's response amplitude operators by base joint (``omega`` rad/s,
        ``gain``, ``phase`` rad); a joint without one follows the water (gain 1, phase 0).
    """

    joints: tuple[str, ...]
    revolute: tuple[bool, ...]
    axes: np.ndarray
    gravity_direction: np.ndarray
    gravity: float
    rao: dict = field(default_factory=dict)


def spectral_density(kind: str, omega: np.ndarray, Hs: float, Tp: float) -> np.ndarray:
    """One-sided wave spectrum S(omega), m^2 s/rad, at omega (rad/s).

    Pierson-Moskowitz in Hs, Tp (``"pm"``, the ISSC/Bretschneider form):
    S = 5/16 Hs^2 omega_p^4 omega^-5 exp(-5/4 (omega_p/omega)^4), whose integral over
    (0, inf) is Hs^2/16. JONSWAP (``"jonswap"``, DNV-RP-C205 Eq. 3.5.5):
    (1 - 0.287 ln gamma) S_PM gamma^exp(-(omega - omega_p)^2 / (2 sigma^2 omega_p^2)),
    gamma = 3.3, sigma = 0.07 below the peak and 0.09 above.
    """
    omega = np.asarray(omega, dtype=float)
    wp = 2 * math.pi / Tp
    pm = 5.0 / 16.0 * Hs**2 * wp**4 * omega**-5.0 * np.exp(-1.25 * (wp / omega) ** 4)
    if kind == "pm":
        return pm
    sigma = np.where(omega <= wp, JONSWAP_SIGMA[0], JONSWAP_SIGMA[1])
    peak = JONSWAP_GAMMA ** np.exp(-((omega - wp) ** 2) / (2 * sigma**2 * wp**2))
    return (1 - 0.287 * math.log(JONSWAP_GAMMA)) * pm * peak


def sea_components(experiment: Experiment, gravity: float) -> dict[str, np.ndarray]:
    """The sea's components: ``omega`` (rad/s), ``amplitude`` (m), ``phase`` (rad) and the
    wave number ``k`` = omega^2 / g (1/m), 200 each (see the module docstring)."""
    wp = 2 * math.pi / experiment.sea_Tp
    omega = np.linspace(SEA_BAND[0] * wp, SEA_BAND[1] * wp, SEA_COMPONENTS)
    d_omega = omega[1] - omega[0]
    amplitude = np.sqrt(2 * spectral_density(experiment.sea_spectrum, omega, experiment.sea_Hs, experiment.sea_Tp) * d_omega)
    phase = np.random.default_rng(experiment.sea_seed).uniform(0, 2 * math.pi, SEA_COMPONENTS)
    return {"omega": omega, "amplitude": amplitude, "phase": phase, "k": omega**2 / gravity}


def sea_gains(base: BaseGeometry, heading: float) -> tuple[np.ndarray, np.ndarray]:
    """How each base joint's anchor follows the sea: (heave gain, slope gain) per joint, so that
    x_a = heave gain * eta + slope gain * slope along the heading. Refuses, by name, a joint the
    sea cannot move: a prismatic one not along gravity, a revolute one not horizontal."""
    up = -np.asarray(base.gravity_direction, dtype=float)
    # A horizontal frame (e1, e2, up), e1 the first world axis' horizontal part.
    for axis in np.eye(3):
        e1 = axis - (axis @ up) * up
        if np.linalg.norm(e1) > 0.5:
            break
    e1 = e1 / np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    direction = math.cos(heading) * e1 + math.sin(heading) * e2
    heave, slope = np.zeros(len(base.joints)), np.zeros(len(base.joints))
    for b, (joint, revolute, axis) in enumerate(zip(base.joints, base.revolute, base.axes)):
        along = float(np.asarray(axis) @ up)
        if not revolute:
            if abs(abs(along) - 1) > 1e-9:
                raise InvalidValue(f"a sea moves a prismatic base joint along gravity (heave); {joint}'s axis "
                                   f"{np.round(axis, 6).tolist()} is not")
            heave[b] = along
        else:
            if abs(along) > 1e-9:
                raise InvalidValue(f"a sea tilts a revolute base joint about a horizontal axis (pitch, roll); "
                                   f"{joint}'s axis {np.round(axis, 6).tolist()} is not horizontal")
            # The normal of the surface z = eta tilts by -(up x grad eta); its component about the axis.
            slope[b] = -float(np.asarray(axis) @ np.cross(up, direction))
    return heave, slope


def response_operators(base: BaseGeometry, omega: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(gain, phase) of each base joint's anchor at the sea's component frequencies ``omega``:
    its RAO table interpolated linearly, or 1 and 0 without one. Refuses a table that does not
    cover the sea's band (its gain there would be a guess)."""
    out = []
    for joint in base.joints:
        table = base.rao.get(joint)
        if table is None:
            out.append((np.ones_like(omega), np.zeros_like(omega)))
            continue
        w = np.asarray(table["omega"], dtype=float)
        if omega[0] < w[0] or omega[-1] > w[-1]:
            raise InvalidValue(f"the RAO of {joint} covers [{w[0]:g}, {w[-1]:g}] rad/s; the sea's components span "
                               f"[{omega[0]:.4g}, {omega[-1]:.4g}] rad/s: extend the table ([rao.{joint}])")
        out.append((np.interp(omega, w, table["gain"]), np.interp(omega, w, table["phase"])))
    return out


@dataclass(frozen=True)
class Series:
    """One base joint's time series from a CSV: times (s, strictly increasing) and values."""

    t: np.ndarray
    value: np.ndarray


def read_series(path: str | Path, kind: str, base: BaseGeometry) -> dict[str, Series]:
    """Read and check a ``force`` or ``anchor`` CSV (see the module docstring).

    Returns
    -------
    dict of str to Series
        Per base joint the file names.

    Raises
    ------
    FileProblem
        If the file cannot be read.
    InvalidValue
        In one line naming the file and what is wrong: the header, a row, a joint that is no
        base joint, a unit for another kind of joint, times that do not increase.
    """
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise file_problem(exc, "reading the excitation file") from None
    except UnicodeDecodeError:
        raise FileProblem(f"excitation file {path} is not a UTF-8 text file") from None
    if not rows:
        raise InvalidValue(f"{path}: empty; the first line is the header t [s],joint,value [UNIT]")
    header = [cell.strip() for cell in rows[0]]
    allowed = CSV_UNITS[kind]
    if len(header) != 3 or header[0] != "t [s]" or header[1] != "joint" or not (
            header[2].startswith("value [") and header[2].endswith("]")):
        raise InvalidValue(f"{path}: the header must be t [s],joint,value [UNIT] with UNIT {' or '.join(allowed)} "
                           f"(got {','.join(header)})")
    units = tuple(u.strip() for u in header[2][len("value ["):-1].split("|"))
    data: dict[str, list[tuple[float, float]]] = {}
    for number, row in enumerate(rows[1:], start=2):
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != 3:
            raise InvalidValue(f"{path}, line {number}: {len(row)} fields, expected 3 (t, joint, value)")
        joint = row[1].strip()
        if joint not in base.joints:
            raise InvalidValue(f"{path}, line {number}: {joint!r} is not a base joint (the base: {', '.join(base.joints)})")
        try:
            t, value = float(row[0]), float(row[2])
        except ValueError:
            raise InvalidValue(f"{path}, line {number}: t and value must be numbers (got {row[0]!r}, {row[2]!r})") from None
        if not (math.isfinite(t) and math.isfinite(value)):
            raise InvalidValue(f"{path}, line {number}: t and value must be finite")
        data.setdefault(joint, []).append((t, value))
    if not data:
        raise InvalidValue(f"{path}: no data rows after the header")
    kinds = {base.revolute[base.joints.index(j)] for j in data}
    expected = tuple(allowed[r] for r in (False, True) if r in kinds)
    if units != expected:
        what = " and ".join(f"{'revolute' if r else 'prismatic'} joints in {allowed[r]}" for r in sorted(kinds))
        raise InvalidValue(f"{path}: the value's unit is [{'|'.join(units)}]; a {kind} on {what} needs "
                           f"value [{'|'.join(expected)}]")
    out = {}
    for joint, pairs in data.items():
        t = np.array([p[0] for p in pairs])
        if len(t) < 2:
            raise InvalidValue(f"{path}: {joint} has one row; interpolation needs two or more")
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            raise InvalidValue(f"{path}: the times of {joint} do not strictly increase ({t[bad[0]]:g} s, then "
                               f"{t[bad[0] + 1]:g} s)")
        out[joint] = Series(t=t, value=np.array([p[1] for p in pairs]))
    return out


def file_sha256(path: str | Path) -> str:
    """SHA-256 of an excitation file's bytes (its provenance)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class Excitation:
    """The streamed excitation of one experiment on one base: its channels at any times.

    Parameters
    ----------
    experiment : Experiment
        Its ``disturbance`` is one of :data:`oscarm.experiment.STREAMED_DISTURBANCES`.
    base : BaseGeometry
    """

    def __init__(self, experiment: Experiment, base: BaseGeometry):
        self.kind, self.base, self.nb = experiment.disturbance, base, len(base.joints)
        self.provenance: dict = {"kind": self.kind}
        if self.kind in ("force", "anchor"):
            self.series = read_series(experiment.disturbance_file, self.kind, base)
            self.provenance.update(file=str(experiment.disturbance_file),
                                   sha256=file_sha256(experiment.disturbance_file))
            horizon = experiment.n_samples * experiment.T
            for joint, s in self.series.items():
                if s.t[0] > 0 or s.t[-1] < horizon * (1 - 1e-12):
                    raise InvalidValue(f"{experiment.disturbance_file}: {joint}'s data cover [{s.t[0]:g}, {s.t[-1]:g}] s, "
                                       f"the run [0, {horizon:g}] s: extend the data or shorten the horizon")
        elif self.kind == "anchor-sines":
            for joint, *_ in experiment.anchor_sines:
                if joint not in base.joints:
                    raise InvalidValue(f"anchor-sines names {joint!r}, which is not a base joint (the base: "
                                       f"{', '.join(base.joints)})")
            self.provenance["sines"] = [list(s) for s in experiment.anchor_sines]
        else:
            self.heave, self.slope = sea_gains(base, experiment.sea_heading)
            self.sea = sea_components(experiment, base.gravity)
            self.response = response_operators(base, self.sea["omega"])
            self.provenance.update(spectrum=experiment.sea_spectrum, Hs=experiment.sea_Hs, Tp=experiment.sea_Tp,
                                   seed=experiment.sea_seed, heading=experiment.sea_heading,
                                   components=SEA_COMPONENTS, band=list(SEA_BAND), rao=sorted(base.rao))
        self.experiment = experiment

    def at(self, t) -> np.ndarray:
        """The channels [force (nb), anchor (nb), anchor_rate (nb)] at times t: shape (len(t), 3 nb),
        or (3 nb,) for a scalar t."""
        scalar = np.ndim(t) == 0
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.zeros((len(t), 3 * self.nb))
        force, anchor, rate = (slice(i * self.nb, (i + 1) * self.nb) for i in range(3))
        if self.kind in ("force", "anchor"):
            for joint, s in self.series.items():
                b = self.base.joints.index(joint)
                if self.kind == "force":
                    out[:, force.start + b] = np.interp(t, s.t, s.value)
                else:
                    out[:, anchor.start + b] = np.interp(t, s.t, s.value)
                    # The slope of the segment [t_i, t_i+1) holding t (the last one at its end).
                    i = np.clip(np.searchsorted(s.t, t, side="right") - 1, 0, len(s.t) - 2)
                    out[:, rate.start + b] = (s.value[i + 1] - s.value[i]) / (s.t[i + 1] - s.t[i])
        elif self.kind == "anchor-sines":
            for joint, amplitude, frequency, phase in self.experiment.anchor_sines:
                b = self.base.joints.index(joint)
                w = 2 * math.pi * frequency
                out[:, anchor.start + b] += amplitude * np.sin(w * t + phase)
                out[:, rate.start + b] += amplitude * w * np.cos(w * t + phase)
        else:
            c = self.sea
            for start in range(0, len(t), _CHUNK):
                tc = t[start:start + _CHUNK, None]
                arg = c["omega"] * tc + c["phase"]
                cos, sin = np.cos(arg), np.sin(arg)
                rows = slice(start, start + len(tc))
                # Joint b's anchor: sum g a cos(w t + phi + psi) (heave) or g a k sin(...) (tilt),
                # with its RAO's gain g and phase psi at each component: cos(x + psi) =
                # cos x cos psi - sin x sin psi.
                for b, (gain, phase) in enumerate(self.response):
                    ga, gc, gs = gain * c["amplitude"], np.cos(phase), np.sin(phase)
                    eta = cos @ (ga * gc) - sin @ (ga * gs)
                    eta_rate = -(sin @ (ga * gc * c["omega"]) + cos @ (ga * gs * c["omega"]))
                    slope = sin @ (ga * c["k"] * gc) + cos @ (ga * c["k"] * gs)
                    slope_rate = cos @ (ga * c["k"] * c["omega"] * gc) - sin @ (ga * c["k"] * c["omega"] * gs)
                    out[rows, anchor.start + b] = self.heave[b] * eta + self.slope[b] * slope
                    out[rows, rate.start + b] = self.heave[b] * eta_rate + self.slope[b] * slope_rate
        return out[0] if scalar else out


#: Rows after the last stage time: the step of the last sample (whose state is discarded) reads
#: a whole sub-step's three stage values from there.
SPARE_ROWS = 2


def excitation_stream(excitation: Excitation, experiment: Experiment) -> np.ndarray:
    """The channels at the RK4 stage times i dt/2, i = 0 .. 2 N T/dt, and :data:`SPARE_ROWS`
    rows of zeros: shape (2 N T/dt + 3, 3 nb)."""
    n = 2 * experiment.n_samples * experiment.substeps + 1
    return np.vstack([excitation.at(np.arange(n) * (experiment.dt / 2)), np.zeros((SPARE_ROWS, 3 * excitation.nb))])
