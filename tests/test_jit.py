"""The compiled-kernel cache (hybridcont/jit.py): kernels compiled by one copy of the package
are loaded, not compiled again, by another copy of the same code at another path (a fresh
clone or reinstall), and an edited kernel file gets a cache of its own.

Truth: numba's own per-dispatcher statistics (cache hits and misses) in fresh processes.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import hybridcont

PKG = Path(hybridcont.__file__).resolve().parent

PROBE = """
import json, numpy as np
from hybridcont.core import condensed
A = np.array([[2.0, 1.0], [4.0, 3.0], [1.0, 0.0]]); B = np.eye(3); perm = np.arange(3)
assert condensed.eliminate(A, B, perm)
s = condensed.eliminate.stats
print(json.dumps({"hits": sum(s.cache_hits.values()), "misses": sum(s.cache_misses.values()),
                  "file": condensed.__file__}))
"""


def _probe(root, cache):
    env = {"PATH": "/usr/bin:/bin", "HYBRIDCONT_CACHE_DIR": str(cache), "PYTHONPATH": str(root)}
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, check=True, cwd=root)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _copy(dst):
    shutil.copytree(PKG, dst / "hybridcont", ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def test_kernels_cached_by_content_survive_a_fresh_copy(tmp_path):
    cache = tmp_path / "cache"
    a, b = _copy(tmp_path / "a"), _copy(tmp_path / "b")
    first = _probe(a, cache)
    assert first["file"].startswith(str(a)) and first["misses"] == 1 and first["hits"] == 0
    assert list(cache.rglob("condensed.eliminate-*.nbi")), "nothing written to HYBRIDCONT_CACHE_DIR"
    assert not list((a / "hybridcont").rglob("*.nbi")), "the in-tree __pycache__ was used"
    second = _probe(b, cache)  # another copy of the same code, elsewhere: loaded, not compiled
    assert second["file"].startswith(str(b)) and second == dict(second, hits=1, misses=0)
    # an edited kernel file: compiled again, into a folder of its own (the first copy keeps its cache)
    k = b / "hybridcont" / "core" / "condensed.py"
    k.write_text(k.read_text() + "\n# edited\n")
    assert _probe(b, cache)["misses"] == 1
    assert len({p.parent.parent for p in cache.rglob("condensed.eliminate-*.nbi")}) == 2
    assert _probe(a, cache)["hits"] == 1
