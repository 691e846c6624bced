"""What a problem is: grids, sets, dynamics (SDEs and control sets), the scheme choice, the
``SegmentProblem`` they make, its TOML file format and that format's JSON Schema.
"""
