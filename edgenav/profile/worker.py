"""What a pool or Dask worker calls: ``call(task)``. Imported before anything else in a worker
(the executor pickles this function first), so the per-episode progress bars of the runner stay
off there: only the driver draws a bar, and workers write nothing to the terminal."""

import os

os.environ.setdefault("TQDM_DISABLE", "1")


def call(task):
    """``task`` = (key, function, args): returns (key, function(*args))."""
    key, fn, args = task
    return key, fn(*args)
