"""The structure-of-arrays emitter's own pieces: its inline sin/cos and its hoisting of invariants."""

from __future__ import annotations

import ctypes

import casadi as ca
import numpy as np
import pytest

from oscarm.manifest import LIBRARY

EPS = np.finfo(float).eps


def _sincos(library_folder, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lib = ctypes.CDLL(str(library_folder / LIBRARY))
    x = np.ascontiguousarray(x, dtype=float)
    s, c = np.empty_like(x), np.empty_like(x)
    ptr = ctypes.POINTER(ctypes.c_double)
    lib.oscarm_sincos_array(ctypes.c_longlong(x.size), x.ctypes.data_as(ptr), s.ctypes.data_as(ptr), c.ctypes.data_as(ptr))
    return s, c


@pytest.mark.parametrize("scale", [1e-6, 1.0, np.pi, 10.0, 1e3, 1e6, 1e12, 2.0**50])
def test_inline_sincos_is_within_one_ulp_of_one_against_libm(default_case, scale):
    """Every emitted step evaluates sin and cos inline; numpy's (libm's, correctly rounded in
    practice) are the reference. Bound: absolute error <= eps (one ulp of 1) on uniform draws
    over [-scale, scale], the lane loop's vector code included (n is not a multiple of 8)."""
    rng = np.random.default_rng(int(scale * 7) % 2**32)
    x = rng.uniform(-scale, scale, 100_003)
    s, c = _sincos(default_case.compiled.folder, x)
    assert np.max(np.abs(s - np.sin(x))) <= EPS
    assert np.max(np.abs(c - np.cos(x))) <= EPS


def test_inline_sincos_quadrant_boundaries_and_non_finite(default_case):
    k = np.arange(-40, 41)
    edges = np.concatenate([k * np.pi / 2, k * np.pi / 4, np.nextafter(k * np.pi / 4, np.inf),
                            np.nextafter(k * np.pi / 4, -np.inf)])
    s, c = _sincos(default_case.compiled.folder, edges)
    assert np.max(np.abs(s - np.sin(edges))) <= EPS
    assert np.max(np.abs(c - np.cos(edges))) <= EPS
    s, c = _sincos(default_case.compiled.folder, np.array([np.nan, np.inf, -np.inf]))
    assert np.isnan(s).all() and np.isnan(c).all()


def test_hoisting_moves_only_what_depends_on_invariant_inputs(tmp_path):
    """A Function of a varying x and a fixed p: the hoisted part computes the p-only values, the
    step reads them, and both compiled together equal the Function (divisions by p become
    products with one reciprocal per design)."""
    import subprocess

    from oscarm.symbolic.codegen import render
    from oscarm.symbolic.soa import emit_soa

    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 2)
    fn = ca.Function("f", [x, p], [ca.vertcat(x[0] / p[0] + ca.sin(x[1]) * p[0] * p[1], x[1] / (p[0] + p[1]) + 1 / p[1],
                                              p[1] ** 2)])
    width = 8
    emitted = emit_soa(fn, "f_soa", width, invariant_inputs=(1,))
    code, n_hoisted = emitted.source, emitted.n_invariant
    step_part = code[code.index("static void f_soa(const"):]
    assert "/" not in step_part.replace("/*", "").replace("*/", ""), "a division by fixed inputs is left in the step"
    driver = f"""
#include <math.h>
#define CASADI_SYMBOL_EXPORT
{render("vector_math.h")}
{code}
void run(const double* x, const double* p, double* out) {{
  double c[{n_hoisted} * {width} + 1];
  const double* in[2] = {{x, p}};
  double* o[1] = {{out}};
  f_soa_invariant(in, c);
  f_soa(in, o, c);
}}
"""
    (tmp_path / "f.c").write_text(driver)
    subprocess.run(["cc", "-O2", "-fPIC", "-shared", "-o", "f.so", "f.c", "-lm"], cwd=tmp_path, check=True)
    lib = ctypes.CDLL(str(tmp_path / "f.so"))
    rng = np.random.default_rng(3)
    X, P = rng.normal(size=(width, 2)), rng.uniform(0.5, 2.0, (width, 2))
    out = np.empty((3, width))
    ptr = ctypes.POINTER(ctypes.c_double)
    xs, ps = np.ascontiguousarray(X.T), np.ascontiguousarray(P.T)
    lib.run(xs.ctypes.data_as(ptr), ps.ctypes.data_as(ptr), out.ctypes.data_as(ptr))
    expected = np.hstack([np.array(fn(X[i], P[i])) for i in range(width)])
    np.testing.assert_allclose(out, expected, rtol=4 * EPS, atol=0)


def _disassembly(library, symbol: str) -> str:
    import shutil
    import subprocess

    if shutil.which("objdump") is None:
        pytest.skip("objdump is not installed")
    return subprocess.run(["objdump", "-d", "--no-show-raw-insn", f"--disassemble={symbol}", str(library)],
                          capture_output=True, text=True, check=True).stdout


def _experiment_options():
    from test_closed_loop import CONFIGURATIONS, REALISM

    return dict(CONFIGURATIONS, **REALISM, **{"paper-corrected": dict(estimate="paper-corrected")})


@pytest.mark.parametrize("name", list(_experiment_options()))
def test_every_configuration_vectorises_without_calls(name):
    """The 8-lane step must stay one vectorised loop: a call left inside it (a sine the inliner
    gave up on, sqrt's errno path) makes GCC compile the lanes one by one, 3-8x slower, with
    unchanged results, so only the machine code shows it. Packed-double multiplies (mulpd)
    appear only in vectorised code; scalar code uses mulsd."""
    from oscarm.experiment import Experiment
    from oscarm.simulation import Simulator

    sim = Simulator(Experiment(**_experiment_options()[name]))
    code = _disassembly(sim.loop.folder / LIBRARY, "oscarm_loop_soa8")
    lines = [line for line in code.splitlines() if "\t" in line]
    assert not [line for line in lines if "call" in line], "calls inside the lane loop"
    assert sum("mulpd" in line for line in lines) > 100


def test_products_folded_into_multiply_adds_are_not_computed_alone():
    """The dead-value pass: x0 x1 + x2 and x0 x1 - x3 fold the product into two fused
    multiply-adds, so the product itself is never written; the emitter says so."""
    from oscarm.symbolic.soa import emit_soa

    x = ca.SX.sym("x", 4)
    product = x[0] * x[1]
    fn = ca.Function("f", [x], [ca.vertcat(product + x[2], product - x[3], ca.sin(x[0]))])
    emitted = emit_soa(fn, "f_soa", 8)
    assert emitted.n_dead == 1
    body = emitted.source
    assert body.count("OSCARM_FMA(") == 2
    assert " * " not in "".join(line for line in body.splitlines() if line.strip().startswith("const double v"))
