"""The Markov-inequality switching of Theorem 1: the bounds (9) and (10) and the
``SwitchingSupervisor``. It needs only the tables of U, so it depends on no solver.
"""
