"""A Panda on a ship's deck: hold a 6-D tool pose under a seeded sea, without and with base
damping through the null space (the extended study of `oscarm reproduce --extended`).

    python examples/ship_deck.py [OUT_DIR] [HORIZON_S] [--quick]

Needs example-robot-data (`make test` installs it). The first run builds two closed-loop kernels
of the 11-coordinate model (about 10 s each on 2 cores); later runs reuse them. ``--quick``: the case
without base damping alone (one kernel).
"""

import sys
from pathlib import Path

from oscarm.runtime.output import write_outputs
from oscarm.ship_deck import BASE_DAMPING, run_ship_deck, ship_deck_figures

args = [a for a in sys.argv[1:] if a != "--quick"]
out = Path(args[0]) if args else Path("out-ship-deck")
horizon = float(args[1]) if len(args) > 1 else 10.0
cases = (next(iter(BASE_DAMPING)),) if "--quick" in sys.argv else None
study = run_ship_deck(horizon=horizon, progress=lambda message: print(f"- {message}", flush=True), cases=cases)
write_outputs(out, ship_deck_figures(study["runs"]))
for label, s in study["summary"].items():
    if s["diverged"]:
        print(f"{label}: diverged ({s['diverged_reason']})")
        continue
    deck = ", ".join(f"{joint} {value * 1e3:.2f}" for joint, value in s["base_rms"].items())
    print(f"{label}: max position error {s['max_position_error'] * 1e6:.1f} um, "
          f"max orientation error {s['max_orientation_error'] * 1e3:.3f} mrad, deck RMS [mm, mrad]: {deck}, "
          f"panda_joint1 RMS effort {s['effort_rms']['panda_joint1']:.3f} N m")
print(f"figures in {out}/")
