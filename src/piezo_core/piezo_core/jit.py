"""How per-sample code is compiled in this project (numba), and where the compiled code is kept.

``hot``: a per-sample helper (a filter step, a limiter, the stage physics).  Inlined into its
caller at numba-IR level and compiled without NRT reference counting: a non-inlined call
with array arguments costs two atomic refcount operations per array per call, which made a
20 kHz sample cost ~100 ns instead of ~10 ns.  Hot helpers must not allocate.

``scalar``: a helper whose arguments are all scalars and whose body has a loop with an early
return.  Compiled without NRT and called, not IR-inlined.

``kernel``: a loop over a block of samples calling hot helpers.  Also without NRT, so it
cannot allocate either: callers pass outputs and scratch arrays in.  State that changes every
sample is kept in local variables and written back once per block.

The on-disk cache: numba keys a cached function on its own source file only, so a kernel
that inlined a helper from another module would silently keep the old helper after that
module changed.  The cache therefore lives in a directory named after a hash of every
source file of the packages that hold compiled code (``PIEZO_NUMBA_CACHE`` sets the parent,
default ``~/.cache/piezo_numba``): any change of any of them starts a fresh cache.
"""
import hashlib
import importlib.util
import os

import numba
from numba import njit

__all__ = ["hot", "scalar", "kernel", "cached", "cache_dir"]

_JIT_PACKAGES = ("piezo_core", "piezo_feedback", "piezo_feedforward", "piezo_ident", "piezo_plant_sim")


def _source_hash():
    h = hashlib.sha256()
    for pkg in _JIT_PACKAGES:
        spec = importlib.util.find_spec(pkg)
        if spec is None or not spec.submodule_search_locations:
            continue
        for d in spec.submodule_search_locations:
            for name in sorted(os.listdir(d)):
                if name.endswith(".py"):
                    h.update(pkg.encode() + b"/" + name.encode())
                    with open(os.path.join(d, name), "rb") as f:
                        h.update(f.read())
    h.update(numba.__version__.encode())
    return h.hexdigest()[:16]


def cache_dir():
    """Directory of this source tree's compiled-code cache."""
    base = os.environ.get("PIEZO_NUMBA_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "piezo_numba")
    return os.path.join(base, _source_hash())


numba.config.CACHE_DIR = cache_dir()


def hot(fn):
    return njit(cache=True, _nrt=False, inline="always")(fn)


def scalar(fn):
    return njit(cache=True, _nrt=False)(fn)


def kernel(fn):
    return njit(cache=True, _nrt=False)(fn)


def cached(fn=None, **options):
    """A regular numba function (NRT on: may allocate), cached in :func:`cache_dir`."""
    if fn is None:
        return lambda f: njit(cache=True, **options)(f)
    return njit(cache=True, **options)(fn)
