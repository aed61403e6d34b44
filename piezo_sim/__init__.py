"""piezo_sim: a simulated piezoelectric stage (eq. 2 of the paper) and the in-process closed loop.

Depends on ``piezo_control``; never the other way round.
"""
