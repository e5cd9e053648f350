"""Closed-loop simulation speed against the peers, in one run (see BENCHMARKS.md).

The workload: the 2 s step response of exact CCTC at dt = 1 ms with RK4 (2,000 steps), the
default model, Kp = 40, Kd = 10, Ki = 0. Steps/s = designs x RK4 steps per wall-clock second.
Peers compute the same closed loop (continuous mode: the controller in every RK4 stage) unless
stated: Pinocchio numeric in a Python RK4 loop, scipy's solve_ivp with a Pinocchio right-hand
side, CasADi's virtual machine and CasADi's own generated C for the same step Function, and
MuJoCo's mj_step with its RK4 integrator on an equivalent MJCF (raw physics, no controller).
"""

from __future__ import annotations

import math
import subprocess
import tempfile
import timeit
from pathlib import Path

import numpy as np

N_STEPS = 2000
DT = 1e-3


def _best(fn, number=1, repeat=3) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number


def ours(batch: int = 1000) -> dict:
    from oscarm.experiment import Experiment, Gains
    from oscarm.simulation import Simulator

    out = {}
    rng = np.random.default_rng(0)
    designs = Gains.of(rng.uniform(10, 50, (batch, 2)), rng.uniform(5, 40, (batch, 2)), 0.0)
    for mode in ("continuous", "sampled"):
        sim = Simulator(Experiment(mode=mode), reference_path=True)
        one = Gains.of(40.0, 10.0, 0.0)
        assert sim.experiment.n_samples == N_STEPS and sim.experiment.T == DT  # what the ratios count
        prep = sim.loop._prepare(sim.experiment, sim.description.params.vector()[None, :])
        inputs = dict(prep["inputs"], gains=sim.loop.gain_array(one, sim.experiment))
        for path in ("reference", "scalar", "fast"):
            # Best of 7: the minimum filters out the moments another VM takes the core.
            seconds = _best(lambda: sim.loop._call(prep["s0"], inputs, sim.experiment, False, 1, path, False),
                            number=20, repeat=7)
            out[f"{mode} one trajectory, {path} path"] = N_STEPS / seconds
        for threads in (1, 2):
            sim.run(designs, store_trajectories=False, nthreads=threads)
            seconds = _best(lambda: sim.run(designs, store_trajectories=False, nthreads=threads), repeat=7)
            out[f"{mode} batch of {batch}, fast path, {threads} thread{'s' if threads > 1 else ''}"] = batch * N_STEPS / seconds
        seconds = _best(lambda: sim.run(designs, store_trajectories=False, nthreads=2, path="reference"))
        out[f"{mode} batch of {batch}, CasADi-step reference path, 2 threads"] = batch * N_STEPS / seconds
    return out


def _pinocchio_closed_loop():
    """Exact CCTC with numeric Pinocchio: returns (rhs(t, z), z0) in continuous form."""
    import pinocchio as pin

    from oscarm.urdf import load_description

    description = load_description()
    model = description.pinocchio_model()
    data = model.createData()
    tip = model.getFrameId("tip")
    p = description.params.values()
    K = np.diag([p["Kb"], 0, 0])
    D = np.diag([p["Cb"], 0, 0])
    q0 = np.array([0.0, math.pi / 4, math.pi / 2])
    q0[0] = -pin.computeGeneralizedGravity(model, data, q0)[0] / p["Kb"]
    pin.framesForwardKinematics(model, data, q0)
    Hd = data.oMf[tip].translation[:2] + np.array([0.0145, 0.0329])
    Kp, Kd = 40.0, 10.0
    lwa = pin.LOCAL_WORLD_ALIGNED

    def accel(q, v):
        pin.computeJointJacobians(model, data, q)
        pin.framesForwardKinematics(model, data, q)
        J = pin.getFrameJacobian(model, data, tip, lwa)[:2]
        pin.computeJointJacobiansTimeVariation(model, data, q, v)
        Jd = pin.getFrameJacobianTimeVariation(model, data, tip, lwa)[:2]
        H = data.oMf[tip].translation[:2]
        a = -Jd @ v + Kd * (-(J @ v)) + Kp * (Hd - H)
        Jp = J.T @ np.linalg.inv(J @ J.T)
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        tau = M @ (Jp @ a) + pin.nonLinearEffects(model, data, q, v) + K @ q + D @ v
        return pin.aba(model, data, q, v, tau - K @ q - D @ v)

    def rhs(_, z):
        return np.concatenate([z[3:], accel(z[:3], z[3:])])

    return rhs, np.concatenate([q0, np.zeros(3)])


def pinocchio_python_rk4(steps: int = 400) -> float:
    rhs, z0 = _pinocchio_closed_loop()

    def run():
        z = z0.copy()
        for k in range(steps):
            t = k * DT
            k1 = rhs(t, z)
            k2 = rhs(t, z + DT / 2 * k1)
            k3 = rhs(t, z + DT / 2 * k2)
            k4 = rhs(t, z + DT * k3)
            z = z + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    return steps / _best(run)


def scipy_solve_ivp() -> tuple[float, int]:
    from scipy.integrate import solve_ivp

    rhs, z0 = _pinocchio_closed_loop()
    sol = None

    def run():
        nonlocal sol
        sol = solve_ivp(rhs, (0, N_STEPS * DT), z0, method="RK45", rtol=1e-8, atol=1e-10)

    seconds = _best(run, repeat=2)
    return N_STEPS / seconds, int(sol.nfev)


def _step_with_cse(sim):
    """The kernel's step Function after casadi.cse, as both of our paths compile it."""
    import json

    import casadi as ca

    step = ca.Function.deserialize(json.loads((sim.loop.folder / "functions.json").read_text())["step"])
    ins = step.sx_in()
    return ca.Function("step", ins, ca.cse(step.call(ins)), step.name_in(), step.name_out())


def casadi_peers(batch: int = 1000) -> dict:
    """CasADi's VM and its generated C for the same step Function (continuous mode)."""
    import casadi as ca

    from oscarm.experiment import Experiment, Gains
    from oscarm.simulation import Simulator

    sim = Simulator(Experiment(mode="continuous"))
    step = _step_with_cse(sim)
    prep = sim.loop._prepare(sim.experiment, sim.description.params.vector()[None, :])
    ins = prep["inputs"]
    gains = sim.loop.gain_array(Gains.of(40.0, 10.0, 0.0), sim.experiment)[0]
    t = np.arange(N_STEPS)[None, :] * DT
    args = [prep["s0"][0], t, ins["w"][0], gains, ins["p_plant"], ins["p_ctrl"], ins["ref"], ins["cfg"]]
    # Inputs are converted to casadi.DM once, outside the timed calls, at full size (one column
    # per step and design): converting numpy arrays on each call, or letting map/mapaccum
    # broadcast single columns, costs more than the simulation itself (4x for one trajectory).
    columns = [np.asarray(a, float).reshape(-1, 1) for a in args]
    one_args = [ca.DM(columns[0]), ca.DM(t)] + [ca.DM(np.tile(a, (1, N_STEPS))) for a in columns[2:]]
    out = {}
    sim_vm = step.mapaccum("sim", N_STEPS)
    out["CasADi virtual machine, one trajectory"] = N_STEPS / _best(lambda: sim_vm(*one_args), repeat=2)
    with tempfile.TemporaryDirectory() as tmp:
        batched = sim_vm.map(batch, "thread", 2)
        step_map = step.map(batch, "thread", 2)
        cg = ca.CodeGenerator("peer.c")
        for fn in (sim_vm, batched, step_map):
            cg.add(fn)
        cg.generate(tmp + "/")
        subprocess.run(["cc", "-O3", "-march=native", "-fPIC", "-shared", "-pthread", "-o", "peer.so", "peer.c", "-lm"],
                       cwd=tmp, check=True)
        library = str(Path(tmp) / "peer.so")
        one = ca.external("sim", library)
        many = ca.external(batched.name(), library)
        stepper = ca.external(step_map.name(), library)
        out["CasADi generated C, one trajectory"] = N_STEPS / _best(lambda: one(*one_args), number=10)
        many_args = [ca.DM(np.tile(np.asarray(a), (1, batch))) for a in one_args]
        out[f"CasADi generated C, 'thread'-mapped batch of {batch}"] = batch * N_STEPS / _best(lambda: many(*many_args))
        # The other arrangement: the step mapped over the designs, the loop over time in Python.
        fixed = [ca.DM(np.tile(a, (1, batch))) for a in columns[2:]]
        s_start = ca.DM(np.tile(columns[0], (1, batch)))
        times = [ca.DM(np.full((1, batch), k * DT)) for k in range(N_STEPS)]

        def loop(n=400):
            s = s_start
            for k in range(n):
                s, _ = stepper(s, times[k], *fixed)

        out[f"CasADi generated C, 'thread'-mapped step, Python loop over time, batch of {batch} (400 steps, extrapolated)"] = (
            batch * 400 / _best(loop))
    return out


MJCF = """
<mujoco model="arm2r_on_spring_base">
  <option timestep="0.001" integrator="RK4" gravity="0 -9.81 0"/>
  <worldbody>
    <body name="base">
      <joint name="x_b" type="slide" axis="0 1 0" stiffness="800" damping="2"/>
      <geom type="sphere" size="0.005" mass="2.0"/>
      <body name="link1">
        <joint name="theta1" type="hinge" axis="0 0 1"/>
        <geom type="sphere" size="0.005" pos="0.25 0 0" mass="0.5"/>
        <body name="link2" pos="0.25 0 0">
          <joint name="theta2" type="hinge" axis="0 0 1"/>
          <geom type="sphere" size="0.005" pos="0.2 0 0" mass="0.3"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def mujoco_rk4(steps: int = 20000) -> float | None:
    try:
        import mujoco
    except ImportError:
        return None
    model = mujoco.MjModel.from_xml_string(MJCF)
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    data = mujoco.MjData(model)
    data.qpos[:] = [-0.034, math.pi / 4, math.pi / 2]

    def run():
        for _ in range(steps):
            mujoco.mj_step(model, data)

    return steps / _best(run)


def instruction_profile() -> dict:
    """CasADi instructions per closed-loop RK4 step (continuous mode), by kind."""
    import casadi as ca

    from oscarm.experiment import Experiment
    from oscarm.simulation import Simulator

    sim = Simulator(Experiment(mode="continuous"))
    step = _step_with_cse(sim)
    names = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
    counts: dict[str, int] = {}
    for k in range(step.n_instructions()):
        op = names[step.instruction_id(k)]
        counts[op] = counts.get(op, 0) + 1
    arithmetic = sum(counts.get(op, 0) for op in ("OP_ADD", "OP_SUB", "OP_MUL", "OP_NEG", "OP_SQ", "OP_TWICE", "OP_FMIN",
                                                     "OP_FMAX", "OP_FABS", "OP_LT", "OP_LE", "OP_IF_ELSE_ZERO", "OP_NOT",
                                                     "OP_AND", "OP_OR", "OP_FLOOR"))
    return {"instructions": step.n_instructions(), "arithmetic": arithmetic, "divisions": counts.get("OP_DIV", 0),
            "sin_cos": counts.get("OP_SIN", 0) + counts.get("OP_COS", 0), "by_op": counts}


def machine_instructions(library: Path, symbol: str) -> dict:
    """Instructions of a function in the compiled kernel (objdump), its calls and divisions."""
    try:
        text = subprocess.run(["objdump", "-d", "--no-show-raw-insn", f"--disassemble={symbol}", str(library)],
                              capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return {}
    body = [line for line in text.splitlines() if line.startswith(" ") and ":" in line and "\t" in line]
    return {"instructions": len(body), "calls": sum("call" in line for line in body),
            "divisions": sum(("vdivpd" in line or "divsd" in line) for line in body)}


def bounds(library: Path, ghz: float) -> dict:
    """Per-core upper bounds on steps/s from the compiled step's machine code.

    The front end issues at most 4 instructions per cycle, so one step of the scalar emitted code
    takes at least instructions / 4 cycles, and one 8-lane block step of the vector code
    likewise (per lane: / 8). sin and cos are inline, so the code makes no calls; the divisions,
    which issue as one instruction but occupy the divider for many cycles, make the true bound
    lower.
    """
    scalar = machine_instructions(library, "oscarm_loop_soa1")
    vector = machine_instructions(library, "oscarm_loop_soa8")
    out = {"clock_GHz": ghz, "scalar": scalar, "vector": vector}
    if scalar:
        out["scalar_steps_per_s"] = ghz * 1e9 * 4 / scalar["instructions"]
    if vector:
        out["vector_steps_per_s"] = ghz * 1e9 * 4 / vector["instructions"] * 8
    return out


def run() -> dict:
    from oscarm.machine import cpu_ghz

    results = {"ours": ours()}
    results["pinocchio_python_rk4"] = pinocchio_python_rk4()
    results["scipy_solve_ivp"], results["scipy_nfev"] = scipy_solve_ivp()
    results["casadi"] = casadi_peers()
    results["mujoco_rk4"] = mujoco_rk4()
    results["profile"] = instruction_profile()
    from oscarm.experiment import Experiment
    from oscarm.simulation import Simulator

    library = Simulator(Experiment(mode="continuous")).loop.folder / "liboscarm_model.so"
    results["bounds"] = bounds(library, cpu_ghz())
    return results


def markdown(r: dict) -> str:
    base = r["pinocchio_python_rk4"]
    rows = [(k, v) for k, v in r["ours"].items()]
    rows += [("Pinocchio numeric, Python RK4 loop (400 steps, extrapolated)", base),
             (f"scipy solve_ivp RK45 (rtol 1e-8), Pinocchio right-hand side ({r['scipy_nfev']} evaluations; "
              "2 s of simulated time per run)", r["scipy_solve_ivp"])]
    rows += list(r["casadi"].items())
    if r["mujoco_rk4"]:
        rows.append(("MuJoCo mj_step, RK4, equivalent MJCF (raw physics, no controller)", r["mujoco_rk4"]))
    lines = ["| implementation | steps/s | ratio to Pinocchio Python RK4 |", "|---|---:|---:|"]
    for name, value in rows:
        lines.append(f"| {name} | {value:,.0f} | {value / base:,.1f}x |")
    p, b = r["profile"], r["bounds"]
    lines += ["", f"One closed-loop RK4 step (continuous mode, controller in all four stages): {p['instructions']} CasADi "
              f"instructions after `casadi.cse`: {p['arithmetic']} arithmetic and selects, {p['divisions']} divisions, "
              f"{p['sin_cos']} sin/cos."]
    if "vector_steps_per_s" in b:
        lines += ["", f"Compiled, the scalar step is {b['scalar']['instructions']} machine instructions "
                  f"({b['scalar']['divisions']} divisions, {b['scalar']['calls']} calls) and the 8-lane step "
                  f"{b['vector']['instructions']} ({b['vector']['divisions']} divisions, {b['vector']['calls']} calls). "
                  f"At {b['clock_GHz']:.2f} GHz and at most 4 instructions a cycle, one core can do at most "
                  f"{b['scalar_steps_per_s'] / 1e6:.1f} M steps/s with the scalar code and "
                  f"{b['vector_steps_per_s'] / 1e6:.1f} M steps/s with the vector code (a division counted as one "
                  "instruction, so the true bounds are lower)."]
    return "\n".join(lines)
