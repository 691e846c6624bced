"""Locally consistent Markov chains of a problem (Kushner-Dupuis upwind, semi-Lagrangian) and the
edge margins of its Kolmogorov equation. A new scheme goes here.
"""
