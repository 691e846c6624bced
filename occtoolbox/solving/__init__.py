"""From a problem to a controller: the backend registry (solvers are found by name in
``occtoolbox.solvers``, where a new backend goes), solve options, the result type, the
``SegmentController`` and its cache.
"""
