"""The base every layer stands on: argument checks, atomic file writing, progress bars, thread
control and the numba lookup kernels. It imports nothing else of occtoolbox but ``errors``.
"""
