"""A C emitter for CasADi SX Functions in structure-of-arrays layout, vectorised across lanes.

CasADi's own generated code evaluates one instance at a time through a work array. For a batch
of gain designs the same straight-line program runs on many independent inputs, so this
emitter writes the Function's instruction list as the body of a ``#pragma omp simd`` loop over
W lanes, with element e of lane l of every input and output at ``[e * W + l]``. With W = 8 and
AVX-512 each instruction becomes one vector instruction; sin, cos, exp, log and pow call
glibc's vector math library (libmvec) through declarations of our own, since glibc declares
its vector variants only under -ffast-math, which this code must not use. The same emitter with
W = 1 gives register-allocated scalar code for single trajectories.

CasADi's generated code stays the reference: tests/test_closed_loop.py checks this path
against it to 1e-12.
"""

from __future__ import annotations

import casadi as ca

from oscarm.errors import OscarmError

#: Declarations that let GCC call libmvec's vector variants (_ZGVeN8v_sin, ...) from the simd
#: loop; for W = 1 they are the plain libm functions.
VECTOR_MATH = r"""
/* With libmvec (OSCARM_HAVE_LIBMVEC, set by the build when -lmvec links) GCC calls its vector
   variants from simd loops; without it these are the plain libm functions. */
#ifdef OSCARM_HAVE_LIBMVEC
#define OSCARM_VECTOR_MATH __attribute__((simd("notinbranch"), const, nothrow))
#else
#define OSCARM_VECTOR_MATH __attribute__((const, nothrow))
#endif
extern double oscarm_vsin(double) __asm__("sin") OSCARM_VECTOR_MATH;
extern double oscarm_vcos(double) __asm__("cos") OSCARM_VECTOR_MATH;
extern double oscarm_vexp(double) __asm__("exp") OSCARM_VECTOR_MATH;
extern double oscarm_vlog(double) __asm__("log") OSCARM_VECTOR_MATH;
extern double oscarm_vpow(double, double) __asm__("pow") OSCARM_VECTOR_MATH;
static inline double oscarm_round_nearest(double a) {
  double ax = fabs(a), r = (ax + 4503599627370496.0) - 4503599627370496.0;
  return copysign(ax < 4503599627370496.0 ? r : ax, a);
}
static inline double oscarm_floor(double a) { double r = oscarm_round_nearest(a); return r - (double)(r > a); }
static inline double oscarm_ceil(double a) { double r = oscarm_round_nearest(a); return r + (double)(r < a); }
"""

_BINARY = {
    ca.OP_ADD: "{a} + {b}",
    ca.OP_SUB: "{a} - {b}",
    ca.OP_MUL: "{a} * {b}",
    ca.OP_DIV: "{a} / {b}",
    ca.OP_LT: "(double)({a} < {b})",
    ca.OP_LE: "(double)({a} <= {b})",
    ca.OP_EQ: "(double)({a} == {b})",
    ca.OP_NE: "(double)({a} != {b})",
    # Arithmetic on 0/1, not && or ||: GCC turns chains of logical operators into branches,
    # which stop the lane loop from vectorising.
    ca.OP_AND: "(double)({a} != 0) * (double)({b} != 0)",
    ca.OP_OR: "fmax((double)({a} != 0), (double)({b} != 0))",
    ca.OP_IF_ELSE_ZERO: "({a} != 0 ? {b} : 0.0)",
    # C's fmin/fmax semantics (a NaN operand yields the other one), written as selects so that
    # they vectorise without -ffinite-math-only.
    ca.OP_FMIN: "({a} != {a} ? {b} : ({b} != {b} ? {a} : ({a} < {b} ? {a} : {b})))",
    ca.OP_FMAX: "({a} != {a} ? {b} : ({b} != {b} ? {a} : ({a} > {b} ? {a} : {b})))",
    ca.OP_POW: "oscarm_vpow({a}, {b})",
    ca.OP_CONSTPOW: "oscarm_vpow({a}, {b})",
    ca.OP_COPYSIGN: "copysign({a}, {b})",
    ca.OP_ATAN2: "atan2({a}, {b})",
    ca.OP_FMOD: "fmod({a}, {b})",
}
_UNARY = {
    ca.OP_ASSIGN: "{a}",
    ca.OP_NEG: "-{a}",
    ca.OP_SQ: "{a} * {a}",
    ca.OP_TWICE: "2.0 * {a}",
    ca.OP_INV: "1.0 / {a}",
    ca.OP_SQRT: "sqrt({a})",
    ca.OP_FABS: "fabs({a})",
    # floor and ceil do not vectorise without -fno-trapping-math. Rounding to nearest by adding
    # and subtracting 2^52 is exact below 2^52 (above it every double is an integer already),
    # and selects between computed values keep the lane loop branch-free.
    ca.OP_FLOOR: "oscarm_floor({a})",
    ca.OP_CEIL: "oscarm_ceil({a})",
    ca.OP_NOT: "(double)({a} == 0)",
    ca.OP_SIN: "oscarm_vsin({a})",
    ca.OP_COS: "oscarm_vcos({a})",
    ca.OP_EXP: "oscarm_vexp({a})",
    ca.OP_LOG: "oscarm_vlog({a})",
    ca.OP_TAN: "tan({a})",
    ca.OP_ATAN: "atan({a})",
    ca.OP_TANH: "tanh({a})",
    ca.OP_SIGN: "(double)(({a} > 0) - ({a} < 0))",
}


def emit_soa(fn: ca.Function, name: str, width: int) -> str:
    """C source of ``void name(const double* const* in, double* const* out)`` over W lanes.

    Input k element e of lane l is ``in[k][e * W + l]``; likewise for the outputs. Every input
    and output must be dense.
    """
    if not fn.is_a("SXFunction"):
        raise OscarmError("the SoA emitter takes SX Functions")
    for k in range(fn.n_in()):
        if not fn.sparsity_in(k).is_dense():
            raise OscarmError(f"{fn.name()}: input {k} is not dense")
    for k in range(fn.n_out()):
        if not fn.sparsity_out(k).is_dense():
            raise OscarmError(f"{fn.name()}: output {k} is not dense")
    # The same common-subexpression elimination CasADi's reference code gets (codegen.write_sources).
    ins_sx = fn.sx_in()
    fn = ca.Function(fn.name(), ins_sx, ca.cse(fn.call(ins_sx)))
    W = width
    # Divisions cost ~16 cycles per 8 lanes: a denominator shared by several divisions is
    # inverted once and multiplied (one more rounding, ~1 ulp; tested against the reference).
    writer: dict[int, int] = {}
    shared: dict[tuple[int, int], int] = {}
    for k in range(fn.n_instructions()):
        op, ins, outs = fn.instruction_id(k), fn.instruction_input(k), fn.instruction_output(k)
        if op == ca.OP_DIV:
            key = (ins[1], writer.get(ins[1], -1))
            shared[key] = shared.get(key, 0) + 1
        if op != ca.OP_OUTPUT:
            writer[outs[0]] = k
    writer.clear()
    reciprocal: dict[tuple[int, int], str] = {}
    body = []
    for k in range(fn.n_instructions()):
        op = fn.instruction_id(k)
        ins = fn.instruction_input(k)
        outs = fn.instruction_output(k)
        if op == ca.OP_DIV and shared.get((ins[1], writer.get(ins[1], -1)), 0) > 1:
            key = (ins[1], writer.get(ins[1], -1))
            if key not in reciprocal:
                reciprocal[key] = f"r{len(reciprocal)}"
                body.append(f"const double {reciprocal[key]} = 1.0 / w{ins[1]};")
            body.append(f"w{outs[0]} = w{ins[0]} * {reciprocal[key]};")
            writer[outs[0]] = k
            continue
        if op != ca.OP_OUTPUT:
            writer[outs[0]] = k
        if op == ca.OP_INPUT:
            body.append(f"w{outs[0]} = in{ins[0]}[{ins[1] * W} + l];")
        elif op == ca.OP_OUTPUT:
            body.append(f"out{outs[0]}[{outs[1] * W} + l] = w{ins[0]};")
        elif op == ca.OP_CONST:
            body.append(f"w{outs[0]} = {float(fn.instruction_constant(k))!r};")
        elif op in _BINARY:
            body.append(f"w{outs[0]} = " + _BINARY[op].format(a=f"w{ins[0]}", b=f"w{ins[1]}") + ";")
        elif op in _UNARY:
            body.append(f"w{outs[0]} = " + _UNARY[op].format(a=f"w{ins[0]}") + ";")
        else:
            raise OscarmError(f"{fn.name()}: the SoA emitter has no rule for CasADi operation {op}")
    body = [line.replace("inf;", "INFINITY;").replace("= nan;", "= NAN;") for line in body]
    if W == 1:
        # Scalar code: the builtin names let GCC fuse sin and cos of one angle into sincos.
        body = [line.replace("oscarm_vsin(", "sin(").replace("oscarm_vcos(", "cos(").replace("oscarm_vexp(", "exp(")
                .replace("oscarm_vlog(", "log(").replace("oscarm_vpow(", "pow(") for line in body]
    n_work = fn.sz_w()
    decls = ", ".join(f"w{i}" for i in range(n_work))
    # Hoisting the array pointers out of the lane loop lets GCC see unit-stride vector accesses.
    lines = [
        # noinline keeps the step a function of its own, so its machine code can be counted.
        f"__attribute__((noinline)) static void {name}(const double* const* in, double* const* out) {{",
        *(f"  const double* restrict in{k} = in[{k}];" for k in range(fn.n_in())),
        *(f"  double* restrict out{k} = out[{k}];" for k in range(fn.n_out())),
        "  long long l;",
        "#pragma omp simd" if W > 1 else "",
        f"  for (l = 0; l < {W}; ++l) {{",
        f"    double {decls};",
        *("    " + line for line in body),
        "  }",
        "}",
    ]
    return "\n".join(lines) + "\n"
