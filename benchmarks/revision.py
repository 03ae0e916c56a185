"""A project module as it was at a git revision, for benchmarks that time old against new code
in one process (``--compare REV``)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def module_at(rev: str, relpath: str):
    """The module in file `relpath` (e.g. ``"capture/edges.py"``) at git revision `rev`, loaded
    under its own name from a copy in the temporary directory (where numba caches its kernels)."""
    src = subprocess.run(["git", "show", f"{rev}:{relpath}"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    name = f"_{Path(relpath).stem}_{rev}".replace("~", "_").replace("^", "_")
    path = Path(tempfile.gettempdir()) / "markerlab_compare" / rev / f"{name}.py"
    if not path.is_file() or path.read_text() != src:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(src)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module                       # dataclasses look the module up
    spec.loader.exec_module(module)
    return module
