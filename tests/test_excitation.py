"""Base excitation from data (README, "Base motion from data"): force and anchor CSVs, anchor
sines and a seeded sea state, streamed to the kernel at every RK4 stage time.

References: the kernel's own closed-form sine of Eq. 1 (an anchor moving by A sin through a
spring K, undamped, is the force K A sin), the closed-form integral of the Pierson-Moskowitz
spectrum (Hs^2/16 over (0, inf); its share in the band [0.3, 3] omega_p), SciPy's quadrature
of the JONSWAP spectrum, the issue's recipe for the sea's components, and the plain-Python
reference loop (runtime/reference_loop.py) for the compiled kernel.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import quad
from test_bad_input import assert_one_line_error, run_cli

import oscarm
from oscarm.errors import InvalidValue
from oscarm.experiment import Experiment, disturbance_fields
from oscarm.runtime.excitation import BaseGeometry, Excitation, sea_components, sea_gains, spectral_density
from oscarm.runtime.reference_loop import simulate_reference
from oscarm.simulation import Simulator

FIXTURES = Path(__file__).parent / "fixtures"
HEAVE_PITCH = str(FIXTURES / "heave_pitch_2r.toml")
A, F = 0.002, 2.7  # an anchor's amplitude (m) and frequency (Hz)
UNDAMPED = {"Cb": 0.0}


def _write_csv(path: Path, unit: str, rows) -> str:
    lines = (f"{float(t)!r},{joint},{float(value)!r}\n" for t, joint, value in rows)
    path.write_text(f"t [s],joint,value [{unit}]\n" + "".join(lines))
    return str(path)


def _stage_times(experiment: Experiment) -> np.ndarray:
    return np.arange(2 * experiment.n_samples * experiment.substeps + 1) * (experiment.dt / 2)


@pytest.mark.parametrize("mode, dt", [("sampled", 1e-3), ("sampled", 2.5e-4), ("continuous", 5e-4)])
def test_an_anchor_sine_through_an_undamped_spring_is_the_kernels_sine_force(mode, dt):
    """x_a = A sin(2 pi f t) pulls through K as the force K A sin(2 pi f t): the streamed run
    equals the closed-form sine of Eq. 1 to rounding, with sub-steps (each reads its own stage
    times) and in both modes; CasADi's own step (the reference path) too where there are sub-steps."""
    options = dict(horizon=0.6, mode=mode, dt=dt)
    substeps = dt < 1e-3
    anchor = Simulator(Experiment(disturbance="anchor-sines", anchor_sines=[("x_b", A, F, 0.0)], **options), None,
                       UNDAMPED, reference_path=substeps)
    Kb = anchor.description.params.values()["Kb"]
    sine = Simulator(Experiment(disturbance="sine", disturbance_amplitude=Kb * A, disturbance_frequency=F, **options),
                     None, UNDAMPED)
    streamed, closed = anchor.run(), sine.run()
    # It acts: the same kernel with the sine's amplitude 0 (a run-time input) moves otherwise.
    still = sine.loop.run(None, replace(sine.experiment, disturbance_amplitude=0.0), p_plant=sine.p_plant)
    assert np.abs(closed.q[0] - still.q[0]).max() > 1e-5
    for path in ("fast", "scalar", "reference")[:3 if substeps else 2]:
        run = streamed if path == "fast" else anchor.run(path=path)
        assert np.abs(run.q[0] - closed.q[0]).max() <= 1e-12, path
        assert np.abs(run.e[0] - closed.e[0]).max() <= 1e-12, path


@pytest.mark.parametrize("kind, unit", [("force", "N"), ("anchor", "m")])
def test_a_csv_sampled_at_the_stage_times_reproduces_the_closed_form(tmp_path, kind, unit):
    """Linear interpolation returns a CSV's own values at its times: a force (or an undamped
    anchor) tabulated at the stage times i dt/2 gives the closed-form sine's run."""
    experiment = Experiment(horizon=0.5, dt=5e-4)
    t = _stage_times(experiment)
    sim = Simulator(Experiment(horizon=0.5, dt=5e-4, disturbance="sine", disturbance_amplitude=1.6,
                               disturbance_frequency=F), None, UNDAMPED)
    Kb = sim.description.params.values()["Kb"]
    values = 1.6 * np.sin(2 * math.pi * F * t) / (1.0 if kind == "force" else Kb)
    path = _write_csv(tmp_path / "data.csv", unit, zip(t, ["x_b"] * len(t), values))
    data = Simulator(Experiment(horizon=0.5, dt=5e-4, disturbance=kind, disturbance_file=path), None, UNDAMPED)
    run, closed = data.run(), sim.run()
    assert np.abs(run.q[0] - closed.q[0]).max() <= 1e-12
    assert run.provenance["excitation"] == {"kind": kind, "file": path,
                                            "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest()}


def test_an_edited_csv_is_read_again_by_the_same_simulator(tmp_path):
    """The prepared inputs are cached per experiment; a CSV edited between two runs of one
    Simulator is read again (results and provenance of the new data, as a fresh Simulator gives)."""
    experiment = Experiment(horizon=0.2, disturbance="force", disturbance_file=str(tmp_path / "push.csv"))
    _write_csv(tmp_path / "push.csv", "N", [(0.0, "x_b", 0.0), (0.1, "x_b", 5.0), (0.3, "x_b", 0.0)])
    sim = Simulator(experiment)
    first = sim.run()
    _write_csv(tmp_path / "push.csv", "N", [(0.0, "x_b", 0.0), (0.1, "x_b", -8.0), (0.25, "x_b", 1.0), (0.3, "x_b", 0.0)])
    second, fresh = sim.run(), Simulator(experiment).run()
    np.testing.assert_array_equal(second.q, fresh.q)
    assert second.provenance["excitation"]["sha256"] == fresh.provenance["excitation"]["sha256"]
    assert second.provenance["excitation"]["sha256"] != first.provenance["excitation"]["sha256"]
    assert np.abs(second.q - first.q).max() > 1e-6


def test_an_anchors_rate_is_its_segments_slope(tmp_path):
    """Knots (0, 0), (1, 2), (3, 1): the anchor is the broken line through them, its rate each
    segment's slope (2, then -0.5), taken from the segment that starts at a knot."""
    path = _write_csv(tmp_path / "anchor.csv", "m", [(0.0, "x_b", 0.0), (1.0, "x_b", 2.0), (3.0, "x_b", 1.0)])
    base = BaseGeometry(("x_b",), (False,), np.array([[0.0, 1.0, 0.0]]), np.array([0.0, -1.0, 0.0]), 9.81)
    ex = Excitation(Experiment(horizon=3.0, disturbance="anchor", disturbance_file=path), base)
    channels = ex.at(np.array([0.0, 0.5, 1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(channels[:, 1], [0.0, 1.0, 2.0, 1.5, 1.0])  # anchor, linear
    np.testing.assert_array_equal(channels[:, 2], [2.0, 2.0, -0.5, -0.5, -0.5])  # rate: the segment's slope
    np.testing.assert_array_equal(channels[:, 0], 0.0)


def test_the_pierson_moskowitz_sea_has_the_closed_form_variance():
    """Sum a_i^2 / 2 is the spectrum's integral over the band: Hs^2/16 times the closed-form
    share exp(-5/4 (1/3)^4) - exp(-5/4 (1/0.3)^4) of PM within [0.3, 3] omega_p."""
    experiment = Experiment(disturbance="sea", sea_spectrum="pm", sea_Hs=2.0, sea_Tp=8.0, sea_seed=3)
    c = sea_components(experiment, 9.81)
    share = math.exp(-1.25 * (1 / 3) ** 4) - math.exp(-1.25 * (1 / 0.3) ** 4)
    assert np.sum(c["amplitude"] ** 2) / 2 == pytest.approx(2.0**2 / 16 * share, rel=2e-3)
    assert len(c["omega"]) == 200 and c["omega"][0] == pytest.approx(0.3 * 2 * math.pi / 8.0)
    np.testing.assert_array_equal(c["phase"], np.random.default_rng(3).uniform(0, 2 * math.pi, 200))
    np.testing.assert_allclose(c["k"], c["omega"] ** 2 / 9.81, rtol=1e-15)


def test_the_jonswap_sea_matches_quadrature_of_its_spectrum():
    experiment = Experiment(disturbance="sea", sea_spectrum="jonswap", sea_Hs=1.5, sea_Tp=6.0)
    c = sea_components(experiment, 9.81)
    wp = 2 * math.pi / 6.0

    def S(w):
        return float(spectral_density("jonswap", np.array([w]), 1.5, 6.0)[0])

    band = quad(S, 0.3 * wp, wp, limit=200)[0] + quad(S, wp, 3 * wp, limit=200)[0]
    assert np.sum(c["amplitude"] ** 2) / 2 == pytest.approx(band, rel=5e-3)
    total = quad(S, 1e-3, wp, limit=200)[0] + quad(S, wp, 50 * wp, limit=200)[0]
    assert total == pytest.approx(1.5**2 / 16, rel=0.02)  # DNV's normalisation of gamma: within 2 %
    grid = np.linspace(0.5 * wp, 2 * wp, 20001)
    assert grid[np.argmax(spectral_density("jonswap", grid, 1.5, 6.0))] == pytest.approx(wp, rel=1e-3)


def test_the_sea_moves_heave_with_the_elevation_and_pitch_with_the_slope():
    """On the heave-pitch base (gravity along -y, pitch about z): the heave anchor is the
    elevation eta(t) and the pitch anchor the surface's tilt about z, +d eta/dx for waves
    travelling along +x (a surface rising toward +x turns its normal toward -x: positive about
    z), and 0 for waves along z."""
    base = BaseGeometry(("heave", "pitch"), (False, True), np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
                        np.array([0.0, -1.0, 0.0]), 9.81)
    t = np.linspace(0, 20, 7)
    experiment = Experiment(disturbance="sea", sea_Hs=1.0, sea_Tp=7.0, sea_seed=5)
    c = sea_components(experiment, 9.81)
    arg = np.outer(t, c["omega"]) + c["phase"]
    eta = np.cos(arg) @ c["amplitude"]
    # eta(x, t) = sum a cos(w t - k x + phi): d eta / dx = sum a k sin(w t + phi) at x = 0.
    slope = np.sin(arg) @ (c["amplitude"] * c["k"])
    channels = Excitation(experiment, base).at(t)
    np.testing.assert_allclose(channels[:, 2], eta, rtol=0, atol=1e-14)
    np.testing.assert_allclose(channels[:, 3], slope, rtol=0, atol=1e-14)
    np.testing.assert_allclose(channels[:, 4], -np.sin(arg) @ (c["amplitude"] * c["omega"]), rtol=0, atol=1e-13)
    across = Excitation(Experiment(disturbance="sea", sea_Hs=1.0, sea_Tp=7.0, sea_seed=5, sea_heading=math.pi / 2), base)
    np.testing.assert_allclose(across.at(t)[:, 3], 0.0, atol=1e-14)
    np.testing.assert_array_equal(channels[:, :2], 0.0)  # no force channel


@pytest.mark.parametrize("axes, revolute, fragment", [
    ([[1.0, 0.0, 0.0]], (False,), "a sea moves a prismatic base joint along gravity (heave); b's axis"),
    ([[0.0, 1.0, 0.0]], (True,), "a sea tilts a revolute base joint about a horizontal axis (pitch, roll); b's axis"),
])
def test_a_base_joint_the_sea_cannot_move_is_refused_by_name(axes, revolute, fragment):
    base = BaseGeometry(("b",), revolute, np.array(axes), np.array([0.0, -1.0, 0.0]), 9.81)
    with pytest.raises(InvalidValue) as info:
        sea_gains(base, 0.0)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def _reference_and_compiled(sim, result, params):
    """The plain-Python loop's states from the run's start (the excitation evaluated at each RK4
    stage's own time) and the compiled run's [q, v]."""
    model = oscarm.compile_model(params, parametric=True)
    p = sim.description.params.vector()
    q0, v0 = result.q[0, 0], result.v[0, 0]
    s0 = np.concatenate([q0, v0, np.zeros(2), np.zeros(2)])
    bases = [sim.joint_names.index(j) for j in sim.loop.base_joints]
    states, _ = simulate_reference(sim.experiment, result.gains[0], model, p, p, s0, result.H0[0], result.x_eq[0], bases,
                                   excitation=sim.loop.excitation(sim.experiment, p))
    return states, np.concatenate([result.q[0], result.v[0]], axis=1)


@pytest.mark.parametrize("disturbance", ["sea", "anchor-sines"])
def test_the_compiled_loop_under_excitation_equals_the_reference_loop(disturbance):
    """A passive heave-pitch base (two joints, damped) under a sea or anchor sines on both
    joints, with sub-steps: the compiled kernel and the plain-Python loop (which evaluates the
    excitation at each stage's own time) agree to 1e-12."""
    fields = dict(sea_Hs=0.02, sea_Tp=2.0, sea_seed=1) if disturbance == "sea" else dict(
        anchor_sines=[("heave", 0.003, 1.3, 0.2), ("pitch", 0.01, 0.8, -1.0)])
    experiment = Experiment(horizon=0.25, dt=5e-4, mode="sampled", passive_base=True, disturbance=disturbance, **fields)
    sim = Simulator(experiment, HEAVE_PITCH)
    result = sim.run()
    states, ours = _reference_and_compiled(sim, result, HEAVE_PITCH)
    assert np.abs(ours).max() > 0 and not result.metrics["diverged"][0]
    assert np.max(np.abs(states[:, :ours.shape[1]] - ours)) <= 1e-12 * max(1, np.abs(ours).max())
    still = Simulator(Experiment(horizon=0.25, dt=5e-4, passive_base=True), HEAVE_PITCH).run()
    assert np.abs(result.base[0] - still.base[0]).max() > 1e-4  # the excitation moves the base


def _csv_case(tmp_path, name, text):
    path = tmp_path / f"{name}.csv"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("kind, text, fragment", [
    ("force", "t [s],joint,value [N]\n0,x_b,1\n0.5,x_b,2\n0.4,x_b,3\n3,x_b,1\n",
     "the times of x_b do not strictly increase (0.5 s, then 0.4 s)"),
    ("force", "t [s],joint,value [N]\n0,x_b,1\n3,theta9,2\n", "line 3: 'theta9' is not a base joint (the base: x_b)"),
    ("anchor", "t [s],joint,value [N]\n0,x_b,1\n3,x_b,2\n", "the value's unit is [N]; a anchor on prismatic joints in m"),
    ("force", "t [s],joint,value [N]\n0,x_b,1\n1,x_b,2\n", "x_b's data cover [0, 1] s, the run [0, 2] s"),
    ("force", "time,joint,value\n0,x_b,1\n", "the header must be t [s],joint,value [UNIT]"),
    ("force", "t [s],joint,value [N]\n0,x_b,one\n3,x_b,2\n", "line 2: t and value must be numbers"),
])
def test_a_bad_csv_is_one_line_and_writes_nothing(tmp_path, capsys, kind, text, fragment):
    path = _csv_case(tmp_path, "bad", text)
    out = tmp_path / "out"
    code, stdout, err = run_cli(["simulate", "--disturbance", f"{kind}:{path}", "--out", str(out)], capsys)
    assert_one_line_error(code, stdout, err, fragment)
    assert not out.exists()


@pytest.mark.parametrize("spec, fragment", [
    ("sea:jonswap:0:6:1", "sea_Hs must be > 0"),
    ("sea:jonswap:1:-6:1", "sea_Tp must be > 0"),
    ("sea:bretschneider:1:6:1", "unknown sea spectrum 'bretschneider'; one of jonswap, pm"),
    ("sea:pm:1:6", "--disturbance expects none, impulse, sine, force:PATH"),
    ("anchor-sines:x_b:1:2", "--disturbance expects"),
    ("anchor-sines:theta1:0.01:1:0", "anchor-sines names 'theta1', which is not a base joint"),
    ("force", "the CSV's path is missing"),
    ("whirlwind", "unknown disturbance 'whirlwind'; --disturbance expects none, impulse, sine"),
])
def test_bad_disturbance_specifications_are_one_line(capsys, spec, fragment):
    assert_one_line_error(*run_cli(["simulate", "--disturbance", spec], capsys), fragment)


def test_disturbance_fields_reset_the_other_kinds():
    assert disturbance_fields("sea:pm:1.5:7:4:0.3") == {
        "disturbance": "sea", "disturbance_file": None, "anchor_sines": (), "sea_spectrum": "pm", "sea_Hs": 1.5,
        "sea_Tp": 7.0, "sea_seed": 4, "sea_heading": 0.3}
    # A config's heading does not survive a flag that gives none: the default comes back.
    assert disturbance_fields("sea:pm:1.5:7:4")["sea_heading"] == Experiment().sea_heading == 0.0
    assert disturbance_fields("force:a.csv")["sea_Hs"] == Experiment().sea_Hs
    with pytest.raises(InvalidValue, match="impulse takes no ':' part"):
        disturbance_fields("impulse:")
    assert disturbance_fields("anchor-sines:heave:0.1:0.2:0;pitch:0.05:0.1:1.5")["anchor_sines"] == (
        ("heave", 0.1, 0.2, 0.0), ("pitch", 0.05, 0.1, 1.5))
    with pytest.raises(InvalidValue, match="disturbance_file is read by the force and anchor disturbances"):
        Experiment(disturbance="sea", disturbance_file="x.csv")


def test_a_config_file_takes_the_flags_disturbance_specification(tmp_path, capsys):
    """``disturbance = "sea:..."`` in [experiment] is the flag's value: the same fields as
    written out; a CSV's path is read next to the file; a field given twice or a malformed
    specification is one line naming the file."""
    from oscarm.experiment import load_experiment

    def config(text):
        path = tmp_path / "exp.toml"
        path.write_text("[experiment]\n" + text)
        return path

    spelled = Experiment(disturbance="sea", sea_spectrum="jonswap", sea_Hs=0.1, sea_Tp=4.0, sea_seed=7, sea_heading=0.5)
    assert load_experiment(config('disturbance = "sea:jonswap:0.1:4:7:0.5"'))[0] == spelled
    assert load_experiment(config('disturbance = "force:push.csv"'))[0].disturbance_file == str(tmp_path / "push.csv")
    sines = load_experiment(config('disturbance = "anchor-sines:x_b:0.01:1:0"'))[0]
    assert sines.disturbance == "anchor-sines" and sines.anchor_sines == (("x_b", 0.01, 1.0, 0.0),)
    # A specification without a heading leaves the table's heading standing.
    headed = load_experiment(config('disturbance = "sea:jonswap:0.1:4:7"\nsea_heading = 0.5'))[0]
    assert headed == spelled
    twice = config('disturbance = "sea:pm:1:6:1"\nsea_Hs = 2.0')
    assert_one_line_error(*run_cli(["simulate", "--config", str(twice)], capsys),
                          "exp.toml", "disturbance = 'sea:pm:1:6:1' sets sea_Hs already")
    # From Python the fields are given (or spelt out from the string by disturbance_fields).
    with pytest.raises(InvalidValue, match=r"from Python it is Experiment\(\*\*oscarm\.experiment\.disturbance_fields"
                                           r"\('sea:jonswap:0.1:4:7:0.5'\)\)"):
        Experiment(disturbance="sea:jonswap:0.1:4:7:0.5")
    assert Experiment(**disturbance_fields("sea:jonswap:0.1:4:7:0.5")) == spelled
    bad = config('disturbance = "sea:pm:1:6"')
    assert_one_line_error(*run_cli(["simulate", "--config", str(bad)], capsys), "exp.toml", "disturbance expects")


KP, KD, KI = 40.0, 10.0, 3.0


def _linear_error(step, t) -> np.ndarray:
    """e(t) of e'' + Kd e' + Kp e + Ki eps = 0 from (eps, e, e') = (0, step, 0), exactly."""
    from scipy.linalg import expm

    A_ = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-KI, -KP, -KD]])
    return np.array([expm(A_ * tk)[1, 1] for tk in t])[:, None] * np.asarray(step)


@pytest.mark.parametrize("feedforward", [True, False])
def test_a_sea_the_controller_is_told_leaves_the_linear_error_dynamics(feedforward):
    """Told the anchor's motion (excitation_feedforward), CCTC on the passive heave-pitch base
    cancels the sea's pull in h_p: the task error obeys the linear closed form to 1e-9 of the
    step, as without a sea; not told, the sea is a disturbance the error shows."""
    from oscarm.experiment import Gains

    experiment = Experiment(horizon=2.0, mode="continuous", passive_base=True, disturbance="sea", sea_Hs=0.02,
                            sea_Tp=2.0, sea_seed=1, excitation_feedforward=feedforward)
    sim = Simulator(experiment, HEAVE_PITCH)
    result = sim.run(Gains.of(KP, KD, KI))
    step = np.asarray(sim.experiment.step)
    gap = np.max(np.abs(result.e[0] - _linear_error(step, result.t)) / np.abs(step))
    assert np.abs(result.base[0]).max() > 1e-3  # the sea moves the base either way
    if feedforward:
        assert gap <= 1e-9
    else:
        assert gap > 0.05


@pytest.mark.parametrize("params, options", [
    (None, dict(mode="sampled", disturbance="anchor-sines", anchor_sines=[("x_b", A, F, 0.3)])),
    (HEAVE_PITCH, dict(mode="continuous", passive_base=True, disturbance="anchor-sines",
                       anchor_sines=[("heave", 0.003, 1.3, 0.2), ("pitch", 0.01, 0.8, -1.0)])),
], ids=["actuated 2R sampled", "passive heave-pitch continuous"])
def test_the_compiled_feedforward_equals_the_reference_loop(params, options):
    experiment = Experiment(horizon=0.3, excitation_feedforward=True, **options)
    sim = Simulator(experiment, params)
    states, ours = _reference_and_compiled(sim, sim.run(), params)
    assert np.max(np.abs(states[:, :ours.shape[1]] - ours)) <= 1e-12 * max(1, np.abs(ours).max())


def test_feedforward_without_a_streamed_excitation_is_refused():
    with pytest.raises(InvalidValue, match="excitation_feedforward tells the controller a streamed excitation") as info:
        Experiment(disturbance="sine", excitation_feedforward=True)
    assert "\n" not in str(info.value)


def _heave_pitch_base(rao=None) -> BaseGeometry:
    return BaseGeometry(("heave", "pitch"), (False, True), np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
                        np.array([0.0, -1.0, 0.0]), 9.81, rao or {})


def test_a_response_operator_scales_and_delays_each_component():
    """RAO gain g and phase psi: the heave anchor is sum g a cos(w t + phi + psi) and the pitch
    anchor sum g a k sin(w t + phi + psi) (constant tables here: the closed form is exact);
    a table of 1 and 0 is no table."""
    experiment = Experiment(disturbance="sea", sea_Hs=1.0, sea_Tp=7.0, sea_seed=5, sea_heading=0.2)
    c = sea_components(experiment, 9.81)
    band = [0.1, 10.0]
    t = np.linspace(0, 30, 11)
    plain = Excitation(experiment, _heave_pitch_base()).at(t)
    unit = {"heave": {"omega": band, "gain": [1.0, 1.0], "phase": [0.0, 0.0]}}
    np.testing.assert_array_equal(Excitation(experiment, _heave_pitch_base(unit)).at(t), plain)
    rao = {"heave": {"omega": band, "gain": [0.5, 0.5], "phase": [0.3, 0.3]},
           "pitch": {"omega": band, "gain": [2.0, 2.0], "phase": [-1.0, -1.0]}}
    shaped = Excitation(experiment, _heave_pitch_base(rao)).at(t)
    arg = np.outer(t, c["omega"]) + c["phase"]
    heading = sea_gains(_heave_pitch_base(), 0.2)[1][1]
    np.testing.assert_allclose(shaped[:, 2], np.cos(arg + 0.3) @ (0.5 * c["amplitude"]), rtol=0, atol=1e-13)
    np.testing.assert_allclose(shaped[:, 3], heading * (np.sin(arg - 1.0) @ (2.0 * c["amplitude"] * c["k"])),
                               rtol=0, atol=1e-13)
    np.testing.assert_allclose(shaped[:, 4], -np.sin(arg + 0.3) @ (0.5 * c["amplitude"] * c["omega"]), rtol=0, atol=1e-12)


def test_a_response_operator_short_of_the_seas_band_is_refused():
    experiment = Experiment(disturbance="sea", sea_Tp=7.0)
    rao = {"heave": {"omega": [0.5, 2.0], "gain": [1.0, 0.2], "phase": [0.0, 0.0]}}
    with pytest.raises(InvalidValue, match=r"the RAO of heave covers \[0.5, 2\] rad/s; the sea's components span "
                                           r"\[0.2693, 2.693\] rad/s: extend the table \(\[rao.heave\]\)") as info:
        Excitation(experiment, _heave_pitch_base(rao))
    assert "\n" not in str(info.value)


def _with_rao(tmp_path, table: str) -> str:
    text = (FIXTURES / "heave_pitch_2r.toml").read_text().replace('xacro = "heave_pitch_2r.urdf.xacro"',
                                                                  f'xacro = "{FIXTURES / "heave_pitch_2r.urdf.xacro"}"')
    path = tmp_path / "rao.toml"
    path.write_text(text + "\n" + table)
    return str(path)


@pytest.mark.parametrize("table, fragment", [
    ("[rao.theta1]\nomega = [0.1, 10.0]\ngain = [1.0, 1.0]\n", "[rao.theta1]: 'theta1' is not a base joint"),
    ("[rao.heave]\nomega = [1.0, 0.5]\ngain = [1.0, 1.0]\n", "[rao.heave] omega must be > 0 rad/s and strictly increase"),
    ("[rao.heave]\nomega = [0.1, 10.0]\ngain = [1.0, -1.0]\n", "[rao.heave] gain must be >= 0"),
    ("[rao.heave]\nomega = [0.1, 10.0]\ngain = [1.0]\n", "[rao.heave] needs omega, gain (and phase) of one length"),
])
def test_bad_response_operator_tables_are_one_line(tmp_path, capsys, table, fragment):
    assert_one_line_error(*run_cli(["simulate", "--params", _with_rao(tmp_path, table)], capsys), fragment)


def test_a_heave_rao_of_one_half_halves_the_seas_pull(tmp_path):
    """End to end: the parameter file's table reaches the kernel's manifest and the stream; with
    the arm still (no step) and the base passive, a heave gain of 0.5 halves the anchor."""
    table = "[rao.heave]\nomega = [0.05, 20.0]\ngain = [0.5, 0.5]\nphase = [0.0, 0.0]\n"
    experiment = Experiment(horizon=0.2, passive_base=True, disturbance="sea", sea_Hs=0.02, sea_Tp=2.0, sea_seed=1)
    shaped, plain = Simulator(experiment, _with_rao(tmp_path, table)), Simulator(experiment, HEAVE_PITCH)
    assert shaped.loop.rao["heave"]["gain"] == (0.5, 0.5)
    p = shaped.description.params.vector()
    a = shaped.loop.excitation(shaped.experiment, p).at([0.0, 0.1])
    b = plain.loop.excitation(plain.experiment, p).at([0.0, 0.1])
    np.testing.assert_allclose(a[:, 2], 0.5 * b[:, 2], rtol=1e-14)
    np.testing.assert_array_equal(a[:, 3], b[:, 3])  # the pitch joint has no table
    assert shaped.run().provenance["excitation"]["rao"] == ("heave",)


def test_feedforward_the_controller_would_ignore_is_refused_before_a_build(tmp_path, monkeypatch):
    """On an actuated base the told excitation is cancelled with the spring and damper: with
    neither cancelled, and no passive base, it would change nothing, so it is refused."""
    monkeypatch.setenv("OSCARM_GENERATED_DIR", str(tmp_path))
    experiment = Experiment(disturbance="anchor-sines", anchor_sines=[("x_b", A, F, 0.0)], excitation_feedforward=True,
                            cancel_spring=False, cancel_damper=False)
    with pytest.raises(InvalidValue, match="with neither, the controller would ignore it") as info:
        Simulator(experiment)
    assert "\n" not in str(info.value) and not any(tmp_path.iterdir())


@pytest.mark.parametrize("kind", ["anchor", "force"])
def test_the_base_starts_where_its_spring_holds_it_at_t_0(tmp_path, kind):
    """An anchor 4 mm up (or a 5 N push) from t = 0 on: the slider starts at rest at the
    equilibrium the spring holds then, x_eq + x_a(0) (x_eq + f(0) / Kb), not at x_eq with a jolt;
    the base's displacement is still reported from x_eq."""
    value, unit = (0.004, "m") if kind == "anchor" else (5.0, "N")
    path = _write_csv(tmp_path / "start.csv", unit, [(0.0, "x_b", value), (1.0, "x_b", value)])
    sim = Simulator(Experiment(horizon=0.2, disturbance=kind, disturbance_file=path))
    result = sim.run()
    base = result.joint_names.index("x_b")
    Kb = sim.description.params.values()["Kb"]
    shift = value if kind == "anchor" else value / Kb
    assert abs(result.q[0, 0, base] - result.x_eq[0] - shift) <= 1e-12
    assert result.v[0, 0, base] == 0.0
    assert abs(result.base[0, 0] - shift) <= 1e-12
    # K (x - x_a) + g = f there, to Newton's tolerance (the weight read from the compiled g).
    model = sim.loop.model
    q0, p = result.q[0, 0], sim.p_plant
    K, g = model.K(p=p), model.g(q0, p=p)
    anchor, force = (value, 0.0) if kind == "anchor" else (0.0, value)
    assert abs(K[base, base] * (q0[base] - anchor) + g[base] - force) <= 1e-9 * abs(g[base])
    # A batch of plants, each its own spring: each row starts at its own equilibrium.
    rows = np.repeat(sim.p_plant[None, :], 2, axis=0)
    rows[1, sim.parameter_names.index("Kb")] *= 1.5
    batch = sim.run(p_plant=rows)
    for r, stiffness in enumerate(rows[:, sim.parameter_names.index("Kb")]):
        expected = value if kind == "anchor" else value / stiffness
        assert abs(batch.q[r, 0, base] - batch.x_eq[r] - expected) <= 1e-12, r
