"""Stage 4 of the data path: grey relational analysis of gain sweeps (paper Eqs. 24-29).

Not implemented yet: the gain sweeps, grey relational grades, ranking, the Fig. 7
modification process and the Ziegler-Nichols baseline are the subject of the tuning issue.
"""
