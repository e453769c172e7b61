"""The package's structure: no import cycle between its modules, io a leaf below the layouts,
and every module importable first, on its own."""

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torchocc"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict:
    """``{module: {torchocc modules it imports}}``, at module level and inside functions alike."""
    graph = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        name = _module_name(path)
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target.startswith("torchocc"):
                    found.add(target)
                    found.update(f"{target}.{a.name}" for a in node.names)  # `from . import camera`
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names if a.name.startswith("torchocc"))
        graph[name] = found
    modules = set(graph)
    return {m: {t for t in targets if t in modules and t != m} for m, targets in graph.items()}


def test_no_import_cycle():
    """Depth-first search for a cycle among the package's modules, the package __init__ (which only
    names things lazily) left out; the cycle found is printed."""
    graph = {m: {t for t in ts if t != "torchocc"} for m, ts in _imports().items() if m != "torchocc"}
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t in sorted(graph.get(m, ())):
            if state.get(t) == "open":
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(t):] + [t]))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_io_is_a_leaf_below_the_layouts():
    """The EXR codec imports nothing that reads or runs G-buffers."""
    graph = _imports()
    assert not {t for t in graph["torchocc.io"] if t.startswith(("torchocc.layouts", "torchocc.batch", "torchocc.cli",
                                                                 "torchocc.pipeline", "torchocc.gtao"))}


def test_every_module_imports_first():
    """Each module imported before any other torchocc module (in one interpreter, the package's
    modules dropped from sys.modules between imports): an import that only works after another
    module set something up fails here."""
    names = sorted(m for m in _imports() if m != "torchocc")
    code = ("import importlib, sys\n"
            f"for name in {names!r}:\n"
            "    for loaded in [m for m in sys.modules if m == 'torchocc' or m.startswith('torchocc.')]:\n"
            "        del sys.modules[loaded]\n"
            "    importlib.import_module(name)\n"
            "print('ok', len(" + repr(names) + "))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={"PYOPENGL_PLATFORM": "egl",
                                                                                         "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0 and out.stdout.startswith("ok"), out.stderr[-2000:]
