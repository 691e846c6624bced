"""A controller leaving Python: ``.npz``, netCDF and zarr files, and C99 source for embedded
targets.
"""
