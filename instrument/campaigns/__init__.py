"""Campaigns of virtual experiments: designs of cells, their execution on Dask, their dataset.

- :mod:`.design`: axes (values, linear/log spaces, integer ranges, random draws) and designs
  (grid, Latin hypercube) expanded into cells;
- :mod:`.run`: the Dask client (a scheduler's address or a local cluster) and the cells'
  futures, reported as they finish, cancellable;
- :mod:`.dataset`: the cells as an xarray Dataset (Zarr, NetCDF), its summaries and maps.

What a cell *is* (a session request, validated with the server's bounds) lives with the
session request model, in :mod:`server.campaigns`.
"""

__all__ = ["design", "run", "dataset"]
