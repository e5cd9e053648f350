"""Stage 4 of the data path: tuning the outer-loop gains (paper Section 3, Eqs. 22-31).

:func:`grey_relational_grades` grades one-at-a-time gain families from their RMS tracking
errors, as Tables 1-2 of the paper do (Eqs. 24-29); :mod:`~oscarm.tuning.sweeps` simulates the
families, :mod:`~oscarm.tuning.modification` runs Fig. 7's process and the Ziegler-Nichols
comparison (Eq. 31), :mod:`~oscarm.tuning.search` grids, differential evolution and the ACCTC
Monte Carlo, :mod:`~oscarm.tuning.gm11` the GM(1,1) predictor. Every driver takes a
``simulator`` (a :class:`~oscarm.runtime.simulation.BoundLoop`) and builds nothing itself, so
this stage needs the runtime and nothing before it; results are frozen.
"""

from oscarm.tuning.grey import Design, GreyTable, grey_relational_grades

__all__ = ["Design", "GreyTable", "grey_relational_grades"]
