"""Pictures of grid data and trajectories: slices of a controller's V, U and policy, and
minimum-time trajectories. They read arrays and problems, not solvers.
"""
