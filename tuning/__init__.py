"""Stage 4 of the data path: grey relational analysis of gain sweeps (paper Eqs. 24-29).

:func:`grey_relational_grades` grades one-at-a-time gain families from their RMS tracking
errors, as Tables 1-2 of the paper do. The sweeps themselves, the Fig. 7 modification process
and the Ziegler-Nichols comparison are the subject of the tuning issue and not here yet.
"""

from oscarm.tuning.grey import Design, GreyTable, grey_relational_grades

__all__ = ["Design", "GreyTable", "grey_relational_grades"]
