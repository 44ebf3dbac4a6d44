root: data       # store root (zarr stores and figures)
