"""acquisition/threads.py: busmap's processes run one BLAS thread unless the user sets one."""
from __future__ import annotations

import ctypes
import os
import subprocess
import sys
from pathlib import Path

from acquisition.threads import THREAD_VARIABLES, limit_blas_threads

REPO = Path(__file__).resolve().parents[1]

#: Ask the OpenBLAS numpy loaded how many threads it runs (its getter's name depends on the
#: build: numpy's wheels bundle scipy-openblas with a suffixed ILP64 interface).
PROBE = """
import ctypes, sys
import {module}
import numpy
libs = sorted({{l.split()[-1] for l in open('/proc/self/maps') if 'openblas' in l.lower()}})
lib = ctypes.CDLL(libs[0])
for name in ('scipy_openblas_get_num_threads64_', 'openblas_get_num_threads64_',
             'openblas_get_num_threads'):
    if hasattr(lib, name):
        print(getattr(lib, name)())
        break
else:
    sys.exit('no OpenBLAS thread getter in ' + libs[0])
"""


def blas_threads(module: str, **env: str) -> int:
    clean = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}
    res = subprocess.run([sys.executable, "-c", PROBE.format(module=module)], cwd=REPO,
                         env={**clean, **env}, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return int(res.stdout.split()[-1])


def test_only_unset_variables_are_set():
    env = {"OPENBLAS_NUM_THREADS": "4"}
    assert limit_blas_threads(env) == {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    assert env["OPENBLAS_NUM_THREADS"] == "4"


def test_the_command_line_runs_one_blas_thread_unless_told():
    # the probe itself, without busmap, gets OpenBLAS's default (one per core): the check
    # below can tell the two apart only where there is more than one core
    if (os.cpu_count() or 1) > 1:
        assert blas_threads("json") > 1
    assert blas_threads("acquisition.cli") == 1
    assert blas_threads("acquisition.cli", OPENBLAS_NUM_THREADS="2") == 2
