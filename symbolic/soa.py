"""A C emitter for CasADi SX Functions in structure-of-arrays layout, vectorised across lanes.

CasADi's own generated code evaluates one instance at a time through a work array. For a batch
of gain designs the same straight-line program runs on many independent inputs, so this
emitter writes the Function's instruction list as the body of a ``#pragma omp simd`` loop over
W lanes, with element e of lane l of every input and output at ``[e * W + l]``. With W = 8 and
AVX-512 each instruction becomes one vector instruction. sin and cos are evaluated inline
(:data:`VECTOR_MATH`): a call into a math library would spill every live register of the
step, and the pair costs one range reduction and two short polynomials. exp, log and pow call
glibc's vector math library (libmvec) through declarations of our own, since glibc declares
its vector variants only under -ffast-math, which this code must not use. The same emitter with
W = 1 gives register-allocated scalar code for single trajectories.

CasADi's generated code stays the reference: tests/test_closed_loop.py checks this path
against it to 1e-12.
"""

from __future__ import annotations

import re

import casadi as ca

from oscarm.errors import OscarmError

#: The emitted code's math: sin and cos inline (below), exp, log and pow from glibc's vector
#: math library (libmvec) where it links, else from libm.
VECTOR_MATH = r"""
/* From here on the compiler fuses no multiply-add by itself (CasADi's code above keeps the
   command line's contraction): the emitter writes each fused multiply-add explicitly
   (OSCARM_FMA), so the scalar and the vector code of one step round identically and a design's
   result is the same bit for bit whichever path runs it. */
#ifdef __clang__
#pragma STDC FP_CONTRACT OFF
#else
#pragma GCC optimize ("fp-contract=off")
#endif
#ifdef __FMA__
#define OSCARM_FMA(a, b, c) fma(a, b, c)
#else
#define OSCARM_FMA(a, b, c) ((a) * (b) + (c))
#endif
/* With libmvec (OSCARM_HAVE_LIBMVEC, set by the build when -lmvec links) GCC calls its vector
   variants from simd loops; without it these are the plain libm functions. */
#ifdef OSCARM_HAVE_LIBMVEC
#define OSCARM_VECTOR_MATH __attribute__((simd("notinbranch"), const, nothrow))
#else
#define OSCARM_VECTOR_MATH __attribute__((const, nothrow))
#endif
extern double oscarm_vexp(double) __asm__("exp") OSCARM_VECTOR_MATH;
extern double oscarm_vlog(double) __asm__("log") OSCARM_VECTOR_MATH;
extern double oscarm_vpow(double, double) __asm__("pow") OSCARM_VECTOR_MATH;
/* Always inlined: a call left in a lane loop (GCC's inliner gives up on a step with many
   sines) stops the loop from vectorising. */
#define OSCARM_INLINE static inline __attribute__((always_inline))
/* Round to nearest (ties to even) for |a| < 2^51 by adding and subtracting 1.5 * 2^52. */
OSCARM_INLINE double oscarm_rint51(double a) { return (a + 6755399441055744.0) - 6755399441055744.0; }
OSCARM_INLINE double oscarm_round_nearest(double a) {
  double ax = fabs(a), r = (ax + 4503599627370496.0) - 4503599627370496.0;
  return copysign(ax < 4503599627370496.0 ? r : ax, a);
}
OSCARM_INLINE double oscarm_floor(double a) { double r = oscarm_round_nearest(a); return r - (double)(r > a); }
OSCARM_INLINE double oscarm_ceil(double a) { double r = oscarm_round_nearest(a); return r + (double)(r < a); }
/* sin and cos of one angle, inline and branch-free so that a lane loop stays vectorised and
   keeps its registers (a call into the math library spills every live vector register).
   x = n pi/2 + r with |r| <= pi/4: n rounded from x 2/pi, r by Cody-Waite reduction with pi/2
   in two parts (fused multiply-adds make each product exact, so r is accurate to ~1e-16 for
   |x| < 2^50); sin r and cos r by their Taylor series to r^17 and r^16 (truncation < 1e-18 at
   pi/4, coefficients 1/k! rounded to double); the quadrant n mod 4 picks and signs them.
   Absolute error <= 1 ulp of 1 against libm (tests/test_soa.py); NaN and +-inf give NaN.
   Valid for |x| <= 2^50 (about 1e15 rad; without fused multiply-adds the error grows as
   |x| 1e-16 beyond 3e6): a simulation whose angles go further has diverged long before, and its
   bound checks flag it. A NaN guard here cost 9 % of the scalar step (it broke if-conversion).
   Both functions evaluate the same expressions, so GCC computes them once for sin and cos of
   one x. */
OSCARM_INLINE double oscarm_sincos_pick(double x, int want_cos) {
  const double n = oscarm_rint51(x * 0.6366197723675814);
#ifdef __FMA__
  /* The third part of pi/2 (-1.5e-33) would change r by < 2e-18 for |n| < 2^50: left out. */
  const double r = fma(-n, 6.123233995736766e-17, fma(-n, 1.5707963267948966, x));
#else
  /* Without fused multiply-adds: pi/2 in 32-bit parts, so that n * part is exact for
     |n| < 2^21 (|x| < 3e6). */
  double r = x - n * 1.5707963267341256;
  r = r - n * 6.077100506303966e-11;
  r = r - n * 2.0222662487959506e-21;
#endif
  /* Estrin's scheme: the polynomials in z in three levels of fused multiply-adds instead of
     eight in a chain (the single-trajectory step is latency-bound). */
  const double z = r * r, z2 = z * z, z4 = z2 * z2;
  const double ps = OSCARM_FMA(OSCARM_FMA(OSCARM_FMA(2.8114572543455206e-15, z, -7.647163731819816e-13), z2,
                                          OSCARM_FMA(1.6059043836821613e-10, z, -2.505210838544172e-08)), z4,
                               OSCARM_FMA(OSCARM_FMA(2.7557319223985893e-06, z, -0.0001984126984126984), z2,
                                          OSCARM_FMA(0.008333333333333333, z, -0.16666666666666666)));
  const double pc = OSCARM_FMA(OSCARM_FMA(4.779477332387385e-14, z2, OSCARM_FMA(-1.1470745597729725e-11, z, 2.08767569878681e-09)), z4,
                               OSCARM_FMA(OSCARM_FMA(-2.755731922398589e-07, z, 2.48015873015873e-05), z2,
                                          OSCARM_FMA(-0.001388888888888889, z, 0.041666666666666664)));
  const double sin_r = OSCARM_FMA(r * z, ps, r), cos_r = OSCARM_FMA(z2, pc, OSCARM_FMA(-0.5, z, 1.0));
  const double quadrant = n - 4.0 * oscarm_rint51(0.25 * n); /* n mod 4, as -2 .. 2 */
  const double aq = fabs(quadrant);
  const int odd = aq == 1.0;
  if (want_cos) {
    const double v = odd ? sin_r : cos_r;
    return (aq == 2.0) | (quadrant == 1.0) ? -v : v;
  }
  const double v = odd ? cos_r : sin_r;
  return (aq == 2.0) | (quadrant == -1.0) ? -v : v;
}
OSCARM_INLINE double oscarm_sin(double x) { return oscarm_sincos_pick(x, 0); }
OSCARM_INLINE double oscarm_cos(double x) { return oscarm_sincos_pick(x, 1); }
/* Exported for the tests, which check the inline sin and cos against libm. */
CASADI_SYMBOL_EXPORT void oscarm_sincos_array(long long n, const double* x, double* s, double* c) {
  long long i;
#pragma omp simd
  for (i = 0; i < n; ++i) { s[i] = oscarm_sin(x[i]); c[i] = oscarm_cos(x[i]); }
}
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
    ca.OP_SIN: "oscarm_sin({a})",
    ca.OP_COS: "oscarm_cos({a})",
    ca.OP_EXP: "oscarm_vexp({a})",
    ca.OP_LOG: "oscarm_vlog({a})",
    ca.OP_TAN: "tan({a})",
    ca.OP_ATAN: "atan({a})",
    ca.OP_TANH: "tanh({a})",
    ca.OP_SIGN: "(double)(({a} > 0) - ({a} < 0))",
}


def emit_soa(fn: ca.Function, name: str, width: int, invariant_inputs: tuple[int, ...] = ()) -> str:
    """C source of ``void name(const double* const* in, double* const* out)`` over W lanes.

    Input k element e of lane l is ``in[k][e * W + l]``; likewise for the outputs. Every input
    and output must be dense.

    ``invariant_inputs`` names inputs that stay fixed over many calls (a design's gains and
    parameters across its time steps). Every instruction that depends on them alone is then
    moved into ``void name_invariant(const double* const* in, double* c)``, which stores its
    values in ``c`` (``n_invariant`` of them per lane, at ``[slot * W + l]``, the count in a
    comment on the first line), and ``name`` takes ``c`` as a third argument and reads them
    from there: the divisions and products of parameters are done once per design, not once per
    step.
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
    invariant_inputs = set(invariant_inputs)

    # Values are named by the instruction that computes them: operands[k] lists the producing
    # instructions of instruction k's operands (CasADi reuses work variables, so a work index
    # alone does not name a value).
    n = fn.n_instructions()
    op = [fn.instruction_id(k) for k in range(n)]
    operands: list[list[int]] = []
    varying: list[bool] = []
    writer: dict[int, int] = {}
    divisions_by: dict[int, int] = {}
    for k in range(n):
        ins, outs = fn.instruction_input(k), fn.instruction_output(k)
        if op[k] == ca.OP_INPUT:
            operands.append([])
            varying.append(ins[0] not in invariant_inputs)
        elif op[k] == ca.OP_CONST:
            operands.append([])
            varying.append(False)
        else:
            srcs = [writer[i] for i in ins if i >= 0]
            operands.append(srcs)
            varying.append(any(varying[j] for j in srcs))
            if op[k] == ca.OP_DIV:
                divisions_by[srcs[1]] = divisions_by.get(srcs[1], 0) + 1
        if op[k] != ca.OP_OUTPUT:
            writer[outs[0]] = k

    def is_fixed(k: int) -> bool:
        """Whether value k is fixed per design: an invariant input or computed from them."""
        return bool(invariant_inputs) and not varying[k] and op[k] != ca.OP_CONST

    def is_hoisted(k: int) -> bool:
        """Whether instruction k moves into the per-design function."""
        return is_fixed(k) and op[k] not in (ca.OP_INPUT, ca.OP_OUTPUT)

    # Multiply-adds are fused here, not by the compiler (contraction is off for this code; see
    # VECTOR_MATH): a product whose every use is an addition or subtraction is folded into each
    # of them as one fused multiply-add, as GCC itself would, but the same way for every lane
    # width, so the scalar and the vector code agree bit for bit.
    users: dict[int, list[int]] = {}
    for k in range(n):
        for j in operands[k]:
            users.setdefault(j, []).append(k)
    fusable = {k for k in range(n) if op[k] in (ca.OP_MUL, ca.OP_SQ) and users.get(k)
               and all(op[u] in (ca.OP_ADD, ca.OP_SUB) for u in users[k])}

    # Divisions cost ~16 cycles per 8 lanes: a denominator shared by several divisions, or
    # fixed over the steps, is inverted once and multiplied (one more rounding, ~1 ulp; tested
    # against the reference).
    slot: dict[int | tuple[str, int], int] = {}
    reciprocal: dict[int, str] = {}
    step_body, invariant_body = [], []

    def value(j: int, in_step: bool) -> str:
        """How code in the step (in_step) or in the hoisted function reads value j."""
        if op[j] == ca.OP_CONST:
            return _literal(fn.instruction_constant(j))
        if op[j] == ca.OP_INPUT and not varying[j]:
            k_in, e = fn.instruction_input(j)
            return f"in{k_in}[{e * W} + l]"
        if in_step and is_hoisted(j):
            return f"c[{slot[j] * W} + l]"
        return f"v{j}"

    def factors(j: int, in_step: bool) -> tuple[str, str]:
        a = value(operands[j][0], in_step)
        return a, (a if op[j] == ca.OP_SQ else value(operands[j][1], in_step))

    for k in range(n):
        ins, outs = fn.instruction_input(k), fn.instruction_output(k)
        if op[k] == ca.OP_OUTPUT:
            step_body.append(f"out{outs[0]}[{outs[1] * W} + l] = {value(operands[k][0], True)};")
            continue
        if op[k] == ca.OP_CONST or (op[k] == ca.OP_INPUT and not varying[k]):
            continue  # read where used
        hoisted = is_hoisted(k)
        body = invariant_body if hoisted else step_body
        args = [value(j, not hoisted) for j in operands[k]]
        target = f"const double v{k}"
        if op[k] == ca.OP_INPUT:
            line = f"{target} = in{ins[0]}[{ins[1] * W} + l];"
        elif op[k] in (ca.OP_ADD, ca.OP_SUB) and (operands[k][1] in fusable or operands[k][0] in fusable):
            x, y = operands[k]
            if y in fusable:  # x + a b = fma(a, b, x); x - a b = fma(-a, b, x)
                a, b = factors(y, not hoisted)
                line = f"{target} = OSCARM_FMA({'-' if op[k] == ca.OP_SUB else ''}{a}, {b}, {args[0]});"
            else:  # a b + y = fma(a, b, y); a b - y = fma(a, b, -y)
                a, b = factors(x, not hoisted)
                line = f"{target} = OSCARM_FMA({a}, {b}, {'-' if op[k] == ca.OP_SUB else ''}{args[1]});"
        elif op[k] == ca.OP_DIV and (divisions_by.get(operands[k][1], 0) > 1 or is_fixed(operands[k][1])):
            den = operands[k][1]
            if den not in reciprocal:
                if op[den] == ca.OP_CONST:
                    reciprocal[den] = f"(1.0 / {value(den, True)})"  # folded by the compiler
                elif is_fixed(den):
                    reciprocal[den] = f"c[{len(slot) * W} + l]"
                    slot[("reciprocal", den)] = len(slot)
                    invariant_body.append(f"c[{slot[('reciprocal', den)] * W} + l] = 1.0 / {value(den, False)};")
                else:
                    reciprocal[den] = f"r{len(reciprocal)}"
                    body.append(f"const double {reciprocal[den]} = 1.0 / {args[1]};")
            line = f"{target} = {args[0]} * {reciprocal[den]};"
        elif op[k] in _BINARY:
            line = f"{target} = " + _BINARY[op[k]].format(a=args[0], b=args[1]) + ";"
        elif op[k] in _UNARY:
            line = f"{target} = " + _UNARY[op[k]].format(a=args[0]) + ";"
        else:
            raise OscarmError(f"{fn.name()}: the SoA emitter has no rule for CasADi operation {op[k]}")
        body.append(line)
        if hoisted:
            slot[k] = len(slot)
            invariant_body.append(f"c[{slot[k] * W} + l] = v{k};")

    def function(fname: str, signature: str, body: list[str], pointers: list[str]) -> list[str]:
        if W == 1:
            # Scalar code: the plain libm names (GCC knows them as builtins).
            body = [line.replace("oscarm_vexp(", "exp(").replace("oscarm_vlog(", "log(").replace("oscarm_vpow(", "pow(")
                    for line in body]
        return [
            # noinline keeps the step a function of its own, so its machine code can be counted.
            f"__attribute__((noinline)) static void {fname}({signature}) {{",
            *pointers,
            "  long long l;",
            "#pragma omp simd" if W > 1 else "",
            f"  for (l = 0; l < {W}; ++l) {{",
            *("    " + line for line in body),
            "  }",
            "}",
        ]

    # Hoisting the array pointers out of the lane loop lets GCC see unit-stride vector accesses.
    in_ptrs = [f"  const double* restrict in{k} = in[{k}];" for k in range(fn.n_in())]
    out_ptrs = [f"  double* restrict out{k} = out[{k}];" for k in range(fn.n_out())]
    lines = []
    if invariant_inputs:
        lines.append(f"/* {name}: n_invariant = {len(slot)} */")
        lines += function(f"{name}_invariant", "const double* const* in, double* restrict c",
                          invariant_body, [p for k, p in enumerate(in_ptrs) if k in invariant_inputs])
        signature = "const double* const* in, double* const* out, const double* restrict c"
    else:
        signature = "const double* const* in, double* const* out"
    lines += function(name, signature, step_body, in_ptrs + out_ptrs)
    return "\n".join(lines) + "\n"



def _literal(x: float) -> str:
    if x != x:
        return "NAN"
    if x in (float("inf"), float("-inf")):
        return "INFINITY" if x > 0 else "(-INFINITY)"
    return f"({float(x)!r})"


def n_invariant(source: str, name: str) -> int:
    """The number of hoisted values per lane that :func:`emit_soa` wrote for ``name``."""
    match = re.search(rf"/\* {re.escape(name)}: n_invariant = (\d+) \*/", source)
    if not match:
        raise OscarmError(f"no hoisted values recorded for {name}")
    return int(match.group(1))
