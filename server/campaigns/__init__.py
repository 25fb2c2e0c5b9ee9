"""Campaigns of simulated sessions: the specification, its cells, storage and the server's runs.

- :mod:`.spec`: the request model (``POST /api/campaigns``, ``tweezers campaign run``) and its
  validation into cells, every one a valid session request;
- :mod:`.cell`: one cell run in a Dask worker (a pure function of its session config);
- :mod:`.storage`: the campaign tables of the session store;
- :mod:`.runner`: a stored campaign run (and resumed) on a Dask client, its dataset;
- :mod:`.manager`: the server's campaigns, one thread each, resumed on start.
"""

__all__ = ["spec", "cell", "storage", "runner", "manager"]
