"""One BLAS thread per busmap process unless the user says otherwise.

busmap's linear algebra is on small matrices: least squares of a few regressors over a drive,
Delaunay interpolation of a few hundred bins, kriging of at most ``max_kriging_points``. On
such sizes OpenBLAS's extra threads do no useful work; they wait for it by spinning. Beside
other busy processes (`make test`'s two pytest workers and the busmap commands they start, a
fleet's Dask workers, two identifications at a time) the spinning threads take the cores
the work needs: on a 2-core machine under such a load, one ``busmap run`` of a 20-minute drive
took 127 s (52 s of CPU) with OpenBLAS's default threads and 55 s (21 s of CPU) with one, and
``scipy.interpolate.griddata`` on 100 points took 0.9 s instead of 1 ms (docs/identification.md,
"Threads").

The limit must be in the environment before numpy loads OpenBLAS, so the command line sets it
first thing. A variable the user has set is kept (``OPENBLAS_NUM_THREADS=2 busmap run …``).
"""
from __future__ import annotations

import os

#: The thread-count variables of the BLAS/OpenMP runtimes numpy and scipy may load.
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def limit_blas_threads(environ=os.environ, threads: int = 1) -> dict[str, str]:
    """Set each of :data:`THREAD_VARIABLES` the environment does not set to ``threads``;
    returns the variables set. Child processes (busmap subcommands, Dask workers) inherit
    them."""
    set_now = {k: str(threads) for k in THREAD_VARIABLES if k not in environ}
    environ.update(set_now)
    return set_now
