"""Table 1 from simulation: the Kp, Kd, Ki families graded by grey relational analysis."""

from oscarm.simulation import Simulator
from oscarm.tuning.sweeps import PAPER_X_J, sweep

simulator = Simulator()  # the built-in model and the Table 1 experiment; its kernel is built once
table = sweep("x", simulator=simulator)
for family, designs in table.families.items():
    ours = ", ".join(f"{d.x_j:.5f}" for d in designs)
    paper = ", ".join(f"{x:.5f}" for x in PAPER_X_J["x"][family])
    print(f"{family}: x_j ours [{ours}]  paper [{paper}]  Gamma = {table.Gamma[family]:.5f}")
print("rank:", " > ".join(sorted(table.rank, key=table.rank.get)))
