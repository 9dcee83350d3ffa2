"""``njit``: numba's compiler with an on-disk cache that is safe across modules.

numba invalidates a cached function only when its own file changes, not when a function it calls
(and inlines) in another file does, so a stale cache would silently run old physics. Every
compiled module of flexarm uses this decorator, which points numba's cache at a directory named
after a hash of all of those modules' sources: any edit gives a fresh cache. Inside it a
function's entry is named by its package, not its file's path (`_PackageCacheLocator`): the
source tree and the colcon install space share it.
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
from pathlib import Path

import numba
from numba.core import caching

COMPILED_MODULES = ("flexarm_msgs_cfg.kernels", "flexarm_plant.plant", "flexarm_controller.law",
                    "flexarm_controller.trajectories", "flexarm_controller.feedback",
                    "flexarm_controller.estimator", "flexarm_tools.sim.simulation")


def _sources_hash() -> str:
    h = hashlib.sha256()
    for name in COMPILED_MODULES:
        try:
            spec = importlib.util.find_spec(name)
        except ModuleNotFoundError:   # e.g. a driver's machine without flexarm_tools
            spec = None
        if spec is not None and spec.origin:
            h.update(name.encode())
            h.update(Path(spec.origin).read_bytes())
    return h.hexdigest()[:16]


def _cache_dir() -> str:
    base = os.environ.get("NUMBA_CACHE_DIR") or str(Path.home() / ".cache" / "flexarm" / "numba")
    return str(Path(base) / _sources_hash())


numba.config.CACHE_DIR = _cache_dir()


_PACKAGES = ("flexarm_msgs_cfg", "flexarm_plant", "flexarm_controller", "flexarm_tools")


class _PackageCacheLocator(caching.UserProvidedCacheLocator):
    """Where numba caches a function of flexarm's packages: a directory named after its package
    (``flexarm_tools.sim``) instead of the absolute directory of its file (numba's own
    UserProvidedCacheLocator). So the source tree (pytest and the offline tools,
    ``flexarm_use_sources``) and the colcon install space (the nodes, ops/warm_cache in
    scripts/setup), two copies of the same files, share one compiled copy instead of each
    compiling it: 43 s of CPU for the nodes' kernels alone (2026-12-16), spent twice by every
    ``scripts/test --fast`` after an edit of a compiled module. Safe: the directory above it is
    the hash of every compiled module's source (`_cache_dir`), and numba's stamp of a function's
    file is the hash of its content, so a different file never loads another's code."""

    def __init__(self, py_func, py_file):
        super().__init__(py_func, py_file)
        self._cache_path = os.path.join(numba.config.CACHE_DIR,
                                        py_func.__module__.rpartition(".")[0] or "_")

    @classmethod
    def from_function(cls, py_func, py_file):
        if str(getattr(py_func, "__module__", "")).partition(".")[0] not in _PACKAGES:
            return None                   # anything else (a test's own function): numba's
        return super().from_function(py_func, py_file)


if _PackageCacheLocator.__qualname__ not in [c.__qualname__ for c in
                                              caching.CacheImpl._locator_classes]:
    caching.CacheImpl._locator_classes.insert(0, _PackageCacheLocator)   # numba tries them in turn


def njit(func):
    """numba.njit(cache=True) into the source-hashed cache directory; numpy's error model (a
    division by zero gives inf/nan, which the callers check, instead of a branch per division)."""
    return numba.njit(cache=True, error_model="numpy")(func)


# The hot kernels' floating-point freedoms (numba's `fastmath` as a set of LLVM flags): fused
# multiply-add, reassociation (vectorised sums), reciprocals and the sign of zero. Not 'nnan'
# or 'ninf': the kernels detect a NaN pivot and a non-finite state by comparisons that those
# flags would let the compiler delete. Results differ from strict IEEE order in the last bits;
# every user of a kernel (nodes and offline loop) runs the same compiled code, so they agree to
# the bit with each other.
FAST_MATH = frozenset({"contract", "reassoc", "arcp", "nsz"})


def njit_fast(func=None, *, inline: str = "never", refcount: bool = True):
    """`njit` with FAST_MATH, for the per-sample kernels of plant and controller.

    ``inline="always"``: numba inlines the function's IR into its compiled callers (a kernel too
    large for LLVM's own inliner, called in a hot loop); it stays callable on its own.
    ``refcount=False``: numba's runtime off for the function (its `_nrt` option): no atomic
    reference-count updates of the arrays it takes and of the views it makes, which numba cannot
    prune across loops (10 a RK4 stage of `plant_step`, a fifth of its time). Only for a function
    that allocates nothing (numba refuses to compile an allocation without its runtime); the
    caller holds the arrays for the call."""
    def wrap(f):
        return numba.njit(cache=True, error_model="numpy", fastmath=set(FAST_MATH),
                          inline=inline, _nrt=refcount)(f)
    return wrap if func is None else wrap(func)


def bind(func, *args):
    """The compiled entry point of the njit function ``func`` for the types of ``args``.

    Calling it skips numba's per-call type dispatch, which costs several microseconds for the
    named structures the kernels take (numba types a namedtuple in Python, field by field). Only
    for wrappers that pass arguments of exactly these types at every call: they own their
    structures and coerce their inputs to C-contiguous float64 (the entry point does not check)."""
    from numba.core.typing.typeof import Purpose, typeof
    return func.compile(tuple(typeof(a, Purpose.argument) for a in args))
