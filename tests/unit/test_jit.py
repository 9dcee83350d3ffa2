"""flexarm_msgs_cfg.jit: one numba cache entry per function, whichever copy of its file runs it."""
import os

import numba
from numba.core import caching

from flexarm_msgs_cfg import jit, kernels

PROBE = "def twice(x):\n    return 2 * x + {}\n"


def _probe(path, module, constant=1):
    """A njit function of ``module`` whose source file is ``path`` (as when it is imported from
    there); its dispatcher, not yet compiled."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(PROBE.format(constant))
    ns = {"__name__": module}
    exec(compile(path.read_text(), str(path), "exec"), ns)
    return jit.njit(ns["twice"])


def test_the_source_tree_and_the_install_space_share_one_compiled_copy(tmp_path, monkeypatch):
    """Compiled from one copy of a file (the source tree), loaded from another with the same
    content (the install space: another path, another mtime); another content compiles anew."""
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path / "cache"))
    src = tmp_path / "src" / "flexarm_tools" / "probe.py"
    first = _probe(src, "flexarm_tools.probe")
    assert first(3) == 7
    assert first.stats.cache_misses and not first.stats.cache_hits
    installed = tmp_path / "install" / "site-packages" / "flexarm_tools" / "probe.py"
    second = _probe(installed, "flexarm_tools.probe")
    os.utime(installed, (1e9, 1e9))                    # a copy made at another time
    assert second(3) == 7
    assert second.stats.cache_hits and not second.stats.cache_misses
    assert first._cache.cache_path == second._cache.cache_path == \
        str(tmp_path / "cache" / "flexarm_tools")
    edited = _probe(tmp_path / "edited" / "flexarm_tools" / "probe.py", "flexarm_tools.probe", 2)
    assert edited(3) == 8
    assert edited.stats.cache_misses and not edited.stats.cache_hits


def test_other_modules_keep_numbas_locator(tmp_path, monkeypatch):
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path / "cache"))
    other = _probe(tmp_path / "mine" / "probe.py", "mine.probe")
    assert type(other._cache._impl.locator) is caching.UserProvidedCacheLocator
    assert isinstance(kernels.mass_matrix._cache._impl.locator, jit._PackageCacheLocator)
    assert kernels.mass_matrix._cache.cache_path.endswith(os.sep + "flexarm_msgs_cfg")


def test_the_shared_directory_is_below_the_hash_of_the_compiled_sources():
    """What makes sharing safe: the cache directory is named after every compiled module's
    source, so an edit of a callee (inlined, which numba's own stamp would miss) changes it."""
    assert os.path.basename(numba.config.CACHE_DIR) == jit._sources_hash()
