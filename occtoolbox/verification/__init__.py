"""Numbers checked against independent references: the closed-loop check of a controller,
grid-convergence studies and the validation suite against closed forms and other solvers. A new
check goes here.
"""
