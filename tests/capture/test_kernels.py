"""The compiled kernels on first use: one notice, compiled once (every family, in parallel), then
loaded from the cache by every later process.

Each run is a fresh Python process with its own empty numba cache (``NUMBA_CACHE_DIR``), as on a
fresh install; compiling takes several seconds of CPU, hence ``slow``.
"""

import json
import os
import subprocess
import sys

import pytest

from capture.kernels import NOTICE, prepare_kernels

pytest.importorskip("numba")

_SCRIPT = """
import json, time
t = time.perf_counter()
from capture.kernels import prepare_kernels
said = []
compiled = prepare_kernels(notice=said.append)
again = prepare_kernels(notice=said.append)  # loaded in this process: nothing to do
print(json.dumps({"compiled": compiled, "again": again, "said": said,
                  "seconds": time.perf_counter() - t}))
"""


def _fresh_process(cache_dir):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    proc = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, env=env,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_compiled_once_with_one_notice_then_loaded(tmp_path):
    first = _fresh_process(tmp_path)
    assert first["compiled"] is True and first["again"] is False
    assert first["said"] == [NOTICE]  # one line, however many kernels compile
    cached = sorted(p.name for p in tmp_path.rglob("*.nbi"))
    assert any(name.startswith("edges.") for name in cached), cached  # the helper processes'
    assert any(name.startswith("tag_pattern_kernels.") for name in cached), cached
    assert any(name.startswith("triangulation_kernels.") for name in cached), cached
    second = _fresh_process(tmp_path)
    assert second["compiled"] is False and second["said"] == []  # every family loaded


def test_unknown_family():
    with pytest.raises(ValueError, match="Unknown kernel families"):
        prepare_kernels(["edge"])
