"""Single-threaded numerics: BLAS/OpenMP threads change IPOPT's path on a loaded machine.

``pin_environment()`` sets the thread counts before any numeric library loads (the CLI and
the service's workers call it first); ``single_threaded()`` limits the libraries already
loaded for the duration of a solve: numpy's OpenBLAS through threadpoolctl, and the OpenBLAS
that CasADi bundles for MUMPS (which threadpoolctl does not recognise) through its own
``openblas_set_num_threads``.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
from pathlib import Path
from typing import Iterator

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def pin_environment() -> None:
    """One thread per numeric library, unless the user set otherwise."""
    for name in THREAD_VARIABLES:
        os.environ.setdefault(name, "1")


@functools.lru_cache(maxsize=1)
def _casadi_openblas() -> ctypes.CDLL | None:
    try:
        import casadi
    except ImportError:
        return None
    for path in sorted(Path(casadi.__file__).parent.glob("libcasadi-tp-openblas.so*")):
        try:
            lib = ctypes.CDLL(str(path))
            lib.openblas_set_num_threads  # noqa: B018 - the symbol must exist
            return lib
        except (OSError, AttributeError):
            continue
    return None


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """Limit BLAS threads to 1 inside the block."""
    from threadpoolctl import threadpool_limits

    lib = _casadi_openblas()
    if lib is not None:
        lib.openblas_set_num_threads(1)
    with threadpool_limits(limits=1):
        yield
