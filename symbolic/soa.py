"""A C emitter for CasADi SX Functions in structure-of-arrays layout, vectorised across lanes.

CasADi's own generated code evaluates one instance at a time through a work array. For a batch
of gain designs the same straight-line program runs on many independent inputs, so this
emitter writes the Function's instruction list as the body of a ``#pragma omp simd`` loop over
W lanes, with element e of lane l of every input and output at ``[e * W + l]``. With W = 8 and
AVX-512 each instruction becomes one vector instruction. sin and cos are evaluated inline
(``templates/vector_math.h``): a call into a math library would spill every live register of the
step, and the pair costs one range reduction and two short polynomials. exp, log and pow call
glibc's vector math library (libmvec) through declarations of our own, since glibc declares
its vector variants only under -ffast-math, which this code must not use. The same emitter with
W = 1 gives register-allocated scalar code for single trajectories.

CasADi's generated code stays the reference: tests/test_closed_loop.py checks this path
against it to 1e-12.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from oscarm.errors import OscarmError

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


@dataclass(frozen=True)
class EmittedFunction:
    """C source written by :func:`emit_soa`, and what the generator needs to know about it.

    Attributes
    ----------
    name : str
        The C function's name (its hoisted part, if any, is ``name + "_invariant"``).
    width : int
        Lanes W.
    source : str
        The C code of the function(s).
    n_invariant : int
        Hoisted values per lane the step reads back (the ``c`` array holds ``n_invariant * W``).
    n_values : int
        Values computed per lane, in the step and the hoisted function together.
    n_dead : int
        Values of the instruction list left out because nothing reads them (among them every
        product folded into fused multiply-adds).
    """

    name: str
    width: int
    source: str
    n_invariant: int
    n_values: int
    n_dead: int


def emit_soa(fn: ca.Function, name: str, width: int, invariant_inputs: tuple[int, ...] = ()) -> EmittedFunction:
    """C source of ``void name(const double* const* in, double* const* out)`` over W lanes.

    Input k element e of lane l is ``in[k][e * W + l]``; likewise for the outputs. Every input
    and output must be dense.

    ``invariant_inputs`` names inputs that stay fixed over many calls (a design's gains and
    parameters across its time steps). Every instruction that depends on them alone is then
    moved into ``void name_invariant(const double* const* in, double* c)``, which stores the
    values the step reads in ``c`` (:attr:`EmittedFunction.n_invariant` of them per lane, at
    ``[slot * W + l]``), and ``name`` takes ``c`` as a third argument and reads them from there:
    the divisions and products of parameters are done once per design, not once per step. The
    invariant inputs' elements the step reads are copied into ``c`` too, so the step takes no
    pointer to an invariant input: in a loop short of general-purpose registers, each pointer
    held costs spills (the sub-step count made T one more such input; measured ~2 % of the
    8-lane step without the copy).

    Only values that an output needs are written (a dead-value pass over the instruction list,
    after multiply-adds are fused); what is written is unchanged by it.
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

    def is_line(k: int) -> bool:
        """Whether value k is computed by a line of code (not a literal or an invariant input read)."""
        return not (op[k] == ca.OP_CONST or (op[k] == ca.OP_INPUT and not varying[k]))

    # Multiply-adds are fused here, not by the compiler (contraction is off for this code; see
    # templates/vector_math.h): a product whose every use is an addition or subtraction is
    # folded into each of them as one fused multiply-add, as GCC itself would, but the same way
    # for every lane width, so the scalar and the vector code agree bit for bit.
    users: dict[int, list[int]] = {}
    for k in range(n):
        for j in operands[k]:
            users.setdefault(j, []).append(k)
    fusable = {k for k in range(n) if op[k] in (ca.OP_MUL, ca.OP_SQ) and users.get(k)
               and all(op[u] in (ca.OP_ADD, ca.OP_SUB) for u in users[k])}

    def factor_ids(j: int) -> list[int]:
        return [operands[j][0]] * 2 if op[j] == ca.OP_SQ else list(operands[j])

    # Divisions cost ~16 cycles per 8 lanes: a denominator shared by several divisions, or
    # fixed over the steps, is inverted once and multiplied (one more rounding, ~1 ulp; tested
    # against the reference). ("r", den) names that reciprocal.
    def by_reciprocal(k: int) -> bool:
        return op[k] == ca.OP_DIV and (divisions_by.get(operands[k][1], 0) > 1 or is_fixed(operands[k][1]))

    # Plan: what each line reads. A fused addition reads its product's factors, not the
    # product; a division by a reciprocal reads the reciprocal.
    reads: dict = {}
    for k in range(n):
        if op[k] == ca.OP_OUTPUT:
            reads[k] = [operands[k][0]]
        elif not is_line(k):
            continue
        elif op[k] in (ca.OP_ADD, ca.OP_SUB) and (operands[k][1] in fusable or operands[k][0] in fusable):
            x, y = operands[k]
            reads[k] = [x, *factor_ids(y)] if y in fusable else [*factor_ids(x), y]
        elif by_reciprocal(k):
            den = operands[k][1]
            reads[k] = [operands[k][0]] + ([] if op[den] == ca.OP_CONST else [("r", den)])
            reads.setdefault(("r", den), [den])
        else:
            reads[k] = list(operands[k])

    # The dead-value pass: keep what an output needs.
    needed: set = set()
    stack = [k for k in range(n) if op[k] == ca.OP_OUTPUT]
    while stack:
        node = stack.pop()
        if node in needed:
            continue
        needed.add(node)
        stack.extend(r for r in reads[node] if not isinstance(r, int) or is_line(r))
    # Each reciprocal is written just before its first division that is kept.
    reciprocal_at: dict[int, int] = {}
    for k in range(n):
        if k in needed and by_reciprocal(k) and ("r", operands[k][1]) in needed:
            reciprocal_at.setdefault(operands[k][1], k)
    in_step = {node for node in needed if not (isinstance(node, int) and is_hoisted(node))
               and not (isinstance(node, tuple) and is_fixed(node[1]))}
    step_reads = {r for node in in_step for r in reads[node]}

    slot: dict = {}

    def value(j, step: bool) -> str:
        """How code in the step (``step``) or in the hoisted function reads value j."""
        if isinstance(j, tuple):
            den = j[1]
            if is_fixed(den):
                return f"c[{slot[j] * W} + l]"
            return f"r{den}"
        if op[j] == ca.OP_CONST:
            return _literal(fn.instruction_constant(j))
        if op[j] == ca.OP_INPUT and not varying[j]:
            if step:  # copied into c by the hoisted function
                return f"c[{slot[j] * W} + l]"
            k_in, e = fn.instruction_input(j)
            return f"in{k_in}[{e * W} + l]"
        if step and is_hoisted(j):
            return f"c[{slot[j] * W} + l]"
        return f"v{j}"

    def line(k: int, step: bool) -> str:
        ins, outs = fn.instruction_input(k), fn.instruction_output(k)
        if op[k] == ca.OP_OUTPUT:
            return f"out{outs[0]}[{outs[1] * W} + l] = {value(operands[k][0], True)};"
        target = f"const double v{k}"
        if op[k] == ca.OP_INPUT:
            return f"{target} = in{ins[0]}[{ins[1] * W} + l];"
        if op[k] in (ca.OP_ADD, ca.OP_SUB) and (operands[k][1] in fusable or operands[k][0] in fusable):
            x, y = operands[k]
            if y in fusable:  # x + a b = fma(a, b, x); x - a b = fma(-a, b, x)
                a, b = (value(f, step) for f in factor_ids(y))
                return f"{target} = OSCARM_FMA({'-' if op[k] == ca.OP_SUB else ''}{a}, {b}, {value(x, step)});"
            a, b = (value(f, step) for f in factor_ids(x))  # a b + y = fma(a, b, y); a b - y = fma(a, b, -y)
            return f"{target} = OSCARM_FMA({a}, {b}, {'-' if op[k] == ca.OP_SUB else ''}{value(y, step)});"
        if by_reciprocal(k):
            den = operands[k][1]
            inverse = f"(1.0 / {value(den, step)})" if op[den] == ca.OP_CONST else value(("r", den), step)
            return f"{target} = {value(operands[k][0], step)} * {inverse};"
        args = [value(j, step) for j in operands[k]]
        if op[k] in _BINARY:
            return f"{target} = " + _BINARY[op[k]].format(a=args[0], b=args[1]) + ";"
        if op[k] in _UNARY:
            return f"{target} = " + _UNARY[op[k]].format(a=args[0]) + ";"
        raise OscarmError(f"{fn.name()}: the SoA emitter has no rule for CasADi operation {op[k]}")

    # The hoisted function first: it assigns the slots the step reads.
    invariant_body: list[str] = []
    for k in range(n):
        if op[k] == ca.OP_INPUT and not varying[k] and k in step_reads:
            # An invariant input the step reads is copied beside the hoisted values: the step
            # then needs no pointer to it (one general-purpose register fewer per input in a
            # loop that is short of them).
            slot[k] = len(slot)
            k_in, e = fn.instruction_input(k)
            invariant_body.append(f"c[{slot[k] * W} + l] = in{k_in}[{e * W} + l];")
        den = next((d for d, at in reciprocal_at.items() if at == k), None)
        if den is not None and is_fixed(den):
            slot[("r", den)] = len(slot)
            invariant_body.append(f"c[{slot[('r', den)] * W} + l] = 1.0 / {value(den, False)};")
        if k in needed and is_hoisted(k):
            invariant_body.append(line(k, False))
            if k in step_reads:
                slot[k] = len(slot)
                invariant_body.append(f"c[{slot[k] * W} + l] = v{k};")
    step_body: list[str] = []
    for k in range(n):
        den = next((d for d, at in reciprocal_at.items() if at == k), None)
        if den is not None and not is_fixed(den):
            step_body.append(f"const double r{den} = 1.0 / {value(den, True)};")
        if k in needed and not is_hoisted(k):
            step_body.append(line(k, True))

    def function(fname: str, signature: str, body: list[str], pointers: list[str]) -> list[str]:
        if W == 1:
            # Scalar code: the plain libm names (GCC knows them as builtins).
            body = [ln.replace("oscarm_vexp(", "exp(").replace("oscarm_vlog(", "log(").replace("oscarm_vpow(", "pow(")
                    for ln in body]
        return [
            # noinline keeps the step a function of its own, so its machine code can be counted;
            # noclone keeps it under its own name (GCC's IPA-SRA would otherwise rename a step
            # that reads few of its inputs' pointers to name.isra.0).
            f"__attribute__((noinline)) OSCARM_NOCLONE static void {fname}({signature}) {{",
            *pointers,
            "  long long l;",
            "#pragma omp simd" if W > 1 else "",
            f"  for (l = 0; l < {W}; ++l) {{",
            *("    " + ln for ln in body),
            "  }",
            "}",
        ]

    n_lines = sum(1 for k in range(n) if is_line(k) and op[k] != ca.OP_OUTPUT)
    n_values = sum(1 for node in needed if not (isinstance(node, int) and op[node] == ca.OP_OUTPUT))
    n_dead = n_lines - sum(1 for node in needed if isinstance(node, int) and op[node] != ca.OP_OUTPUT)
    # Hoisting the array pointers out of the lane loop lets GCC see unit-stride vector accesses.
    in_ptrs = [f"  const double* restrict in{k} = in[{k}];" for k in range(fn.n_in())]
    out_ptrs = [f"  double* restrict out{k} = out[{k}];" for k in range(fn.n_out())]
    lines = [_NOCLONE, f"/* {name}: {n_values} values per lane ({n_dead} dead ones left out), {len(slot)} hoisted */"]
    if invariant_inputs:
        lines += function(f"{name}_invariant", "const double* const* in, double* restrict c",
                          invariant_body, [p for k, p in enumerate(in_ptrs) if k in invariant_inputs])
        signature = "const double* const* in, double* const* out, const double* restrict c"
    else:
        signature = "const double* const* in, double* const* out"
    step_ptrs = [p for k, p in enumerate(in_ptrs) if k not in invariant_inputs]
    lines += function(name, signature, step_body, step_ptrs + out_ptrs)
    return EmittedFunction(name, W, "\n".join(lines) + "\n", len(slot), n_values, n_dead)

#: GCC's noclone attribute (clang has none, and no IPA-SRA to rename functions), defined once.
_NOCLONE = """#ifndef OSCARM_NOCLONE
#if defined(__GNUC__) && !defined(__clang__)
#define OSCARM_NOCLONE __attribute__((noclone))
#else
#define OSCARM_NOCLONE
#endif
#endif"""


def _literal(x: float) -> str:
    if x != x:
        return "NAN"
    if x in (float("inf"), float("-inf")):
        return "INFINITY" if x > 0 else "(-INFINITY)"
    return f"({float(x)!r})"
