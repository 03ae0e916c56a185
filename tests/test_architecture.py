"""The layers of docs/architecture.md, checked on the imports of every module of the package.

kinematics <- calibration <- capture <- capture.app, with synthetic_images beside the
application: a module may import its own layer and the layers below it, never one above.
Function-level (lazy) imports count as much as top-level ones. The imports are read with
:mod:`ast`, so nothing is imported to check them.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("kinematics", "calibration", "capture", "synthetic_images")

#: Rank of each layer; a module may import modules of its own rank or lower.
RANK = {"kinematics": 0, "calibration": 1, "capture": 2, "capture.app": 3, "synthetic_images": 3}

#: The few edges between the two top layers (docs/architecture.md): the application renders
#: sessions for ``markerlab synth`` and ``markerlab demo``; the renderer writes session.toml
#: with the application's one reader and writer of that file.
ALLOWED_ACROSS = {("synthetic_images", "capture.app.session")}

#: Pairs of modules that may import each other, lazily on one side (a container and the
#: reader of one of its file formats, as pandas does with its I/O modules).
ALLOWED_CYCLES = {frozenset({"capture.trajectories", "capture.trajectories_c3d"})}


def layer(module: str) -> str | None:
    if module == "capture.app" or module.startswith("capture.app."):
        return "capture.app"
    top = module.split(".")[0]
    return top if top in PACKAGES else None


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> list[tuple[str, int]]:
    """Every module of the package that `path` imports (absolute names), with its line."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    here = module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            for alias in node.names:  # ``from kinematics import frames`` imports kinematics.frames
                sub = f"{name}.{alias.name}"
                out.append((sub if sub in MODULES else name, node.lineno))
    return [(name, line) for name, line in out if layer(name) is not None]


def modules() -> dict[str, Path]:
    found = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            found[module_name(path)] = path
    return found


MODULES = modules()


def _known(name: str) -> str | None:
    """The module `name` refers to (a module, or a name imported from a package's module)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def edges() -> dict[str, dict[str, int]]:
    graph: dict[str, dict[str, int]] = {}
    for mod, path in MODULES.items():
        graph[mod] = {}
        for name, line in imports(path):
            target = _known(name)
            if target is not None and target != mod:
                graph[mod].setdefault(target, line)
    return graph


GRAPH = edges()


def test_the_package_is_found():
    assert {"kinematics.frames", "calibration.camera", "capture.triangulation",
            "capture.app.pipeline", "synthetic_images.render"} <= set(MODULES)


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_imports_point_down(mod):
    here = layer(mod)
    wrong = []
    for target, line in GRAPH[mod].items():
        there = layer(target)
        if there == here:
            continue
        if (here, target) in ALLOWED_ACROSS:
            continue
        up = RANK[there] > RANK[here]
        beside = RANK[there] == RANK[here]  # the application and the renderer
        renderer = there == "synthetic_images" and here != "capture.app"
        if up or renderer or (beside and here == "synthetic_images"):
            wrong.append(f"{MODULES[mod].relative_to(ROOT)}:{line} imports {target} ({there} is above {here})")
    assert not wrong, "Imports that point up (docs/architecture.md):\n" + "\n".join(wrong)


def test_no_import_cycles():
    """No two modules import each other through any chain, lazily or not (but the allowed pairs)."""
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []
    counter = [0]

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1 and frozenset(comp) not in ALLOWED_CYCLES:
                cycles.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert not cycles, f"Import cycles: {cycles}"


def test_the_check_catches_an_upward_import(tmp_path):
    """The parser sees lazy and relative imports (so the test above can fail)."""
    src = tmp_path / "calibration" / "x.py"
    src.parent.mkdir()
    src.write_text("def f():\n    from capture.detection import get_dictionary\n"
                   "from ..capture import triangulation\n", encoding="utf-8")
    global ROOT
    saved = ROOT
    ROOT = tmp_path
    try:
        found = [name for name, _ in imports(src)]
    finally:
        ROOT = saved
    assert "capture.detection" in found and "capture.triangulation" in found
    assert "capture.detection" in [name for name, _ in imports(ROOT / "capture" / "trial_detection.py")]


def test_every_module_is_in_the_architecture_page():
    """docs/architecture.md names every module under its package's heading, so that a reader
    (and a new module's author) finds where each part lives."""
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    sections = {}
    for block in text.split("\n**")[1:]:
        title, _, body = block.partition("**")
        sections[title.split()[0]] = body.split("\n**")[0].split("\n## ")[0]
    missing = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if path.name == "__init__.py":
                continue
            name = module_name(path)
            section = "capture.app" if layer(name) == "capture.app" else package
            if f"`{path.name}`" not in sections.get(section, ""):
                missing.append(f"{name} (under **{section}**)")
    assert not missing, "docs/architecture.md does not name: " + ", ".join(missing)
