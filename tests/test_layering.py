"""The package's layering and size limits, read from the source (no module is imported).

* every import points down :data:`LAYERS` (the pieces users compose below the machinery that runs
  stages), no import-time cycle anywhere, and no cycle among the modules of
  :mod:`torchrl_a2.analysis` even counting imports inside functions, apart from the lazy upward
  imports listed in :data:`LAZY_UPWARD`;
* :mod:`torchrl_a2.core.checkpoint` and :mod:`torchrl_a2.keys` are leaves: at import time the first
  imports only the leaf modules :mod:`torchrl_a2.core.artifacts` and :mod:`torchrl_a2.errors`, the
  second nothing of the package (a loader is imported when a checkpoint of its kind is loaded);
* no function over :data:`MAX_FUNCTION_LINES` lines (argument parsers excepted) and no
  ``__init__`` over :data:`MAX_INIT_PARAMETERS` parameters (issue 28);
* the device is resolved only by entry points: ``resolve_device`` is called in public functions and
  methods (no name on the way starts with ``_``), never in a private helper, which takes a resolved
  ``torch.device`` (the CLI's one ``_device`` of the parsed arguments excepted).
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_a2"
MAX_FUNCTION_LINES = 60
MAX_INIT_PARAMETERS = 8

#: Lazy (function-level) imports that point up the analysis, each a convenience method of a
#: machine that calls the module above it: ``m.to_aalpy()`` and ``cls.from_aalpy(a)``.
LAZY_UPWARD = {
    ("torchrl_a2.analysis.moore", "torchrl_a2.analysis.exchange"),
    ("torchrl_a2.analysis.reduced", "torchrl_a2.analysis.exchange"),
    ("torchrl_a2.analysis.keymachine", "torchrl_a2.analysis.exchange"),
}

#: Functions over the limit (``path::qualified name`` -> lines, decorators excluded): none is left;
#: the ratchet stays so that one cannot come back unnoticed.
LONG_FUNCTIONS: dict[str, int] = {}

#: ``__init__`` methods over the limit (-> parameters, ``self`` excluded): none is left.
WIDE_INITS: dict[str, int] = {}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(path: Path, top_level_only: bool = False) -> set[str]:
    """The modules of the package ``path`` imports (``from x import y``: ``x.y`` where that is a module)."""
    tree = ast.parse(path.read_text())
    name, is_package = _module_name(path), path.name == "__init__.py"
    out = set()

    def visit(node):
        for child in ast.iter_child_nodes(node):
            if top_level_only and isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            if isinstance(child, ast.Import):
                out.update(a.name for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                module = _resolve(name, is_package, child)
                out.add(module)
                out.update(f"{module}.{a.name}" for a in child.names)
            visit(child)
    visit(tree)
    return {m for m in out if m == "torchrl_a2" or m.startswith("torchrl_a2.")}


def _modules(under: Path) -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(under.rglob("*.py"))}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (a list of nodes, the first repeated last), or None."""
    state, stack = {}, []

    def dfs(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = dfs(nxt)
                if found:
                    return found
        state[node] = "done"
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state:
            found = dfs(node)
            if found:
                return found
    return None


def test_no_import_cycle_in_analysis():
    modules = _modules(PACKAGE / "analysis")
    graph = {name: {m for m in _imports(path) if m in modules and m != name and (name, m) not in LAZY_UPWARD}
             for name, path in modules.items()}
    cycle = _cycle(graph)
    assert cycle is None, "import cycle in torchrl_a2.analysis: " + " -> ".join(cycle)


#: The layers, lowest first: a module may import (at import time or inside a function) its own
#: package and the packages of lower layers only. The pieces users compose sit below the machinery
#: that runs stages (docs/architecture.md draws it).
LAYERS = (
    ("torchrl_a2._lazy",),
    ("torchrl_a2.errors", "torchrl_a2.keys"),
    ("torchrl_a2.core",),
    ("torchrl_a2.presets", "torchrl_a2.envs"),
    ("torchrl_a2.controllers", "torchrl_a2.modules", "torchrl_a2.analysis"),  # composed pieces
    ("torchrl_a2.evaluation",),
    ("torchrl_a2.training",),
    ("torchrl_a2.explain",),
    ("torchrl_a2.report",),
    ("torchrl_a2.pipeline",),
)


def _package_of(module: str) -> str:
    return ".".join(module.split(".")[:2])


def test_every_import_points_down_the_layers():
    rank = {package: i for i, layer in enumerate(LAYERS) for package in layer}
    found = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    found |= {f"torchrl_a2.{p.stem}" for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    found = {f"torchrl_a2.{p}" if not p.startswith("torchrl_a2.") else p for p in found}
    assert found <= set(rank), f"packages missing from LAYERS: {sorted(found - set(rank))}"
    upward = []
    for name, path in _modules(PACKAGE).items():
        if name == "torchrl_a2":
            continue
        own = _package_of(name)
        for target in _imports(path):
            other = _package_of(target)
            if other != own and other in rank and rank[other] >= rank[own]:
                upward.append(f"{name} imports {target}")
    assert not upward, "imports that do not point down the layers:\n" + "\n".join(sorted(upward))


def test_no_import_cycle_among_modules():
    """No cycle of import-time imports anywhere in the package."""
    modules = _modules(PACKAGE)
    graph = {name: {m for m in _imports(path, top_level_only=True) if m in modules and m != name}
             for name, path in modules.items()}
    cycle = _cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_lazy_upward_imports_are_still_there():
    """An entry of LAZY_UPWARD whose import is gone is removed from the list."""
    modules = _modules(PACKAGE / "analysis")
    stale = [edge for edge in sorted(LAZY_UPWARD) if edge[1] not in _imports(modules[edge[0]])]
    assert not stale, f"remove these from LAZY_UPWARD, they no longer import: {stale}"


@pytest.mark.parametrize("module, allowed", [
    ("core/checkpoint", {"torchrl_a2.core.artifacts", "torchrl_a2.errors"}),
    ("core/artifacts", {"torchrl_a2.errors"}),
    ("core/devices", set()),
    ("core/pretrained", set()),
    ("_lazy", set()),
    ("errors", {"torchrl_a2._lazy"}),
    ("keys", set()),
])
def test_leaf_modules_import_no_layer_above(module, allowed):
    found = _imports(PACKAGE / f"{module}.py", top_level_only=True)
    found = {m for m in found if not any(m.startswith(a + ".") for a in allowed)}  # from x import name
    assert found <= allowed, f"torchrl_a2.{module} imports {sorted(found - allowed)} at import time"


def _functions(path: Path):
    """``(qualified name, node)`` of every function and method in ``path``, nested ones included."""
    def walk(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield prefix + child.name, child
                yield from walk(child, f"{prefix}{child.name}.")
            elif isinstance(child, ast.ClassDef):
                yield from walk(child, f"{prefix}{child.name}.")
            else:
                yield from walk(child, prefix)
    yield from walk(ast.parse(path.read_text()), "")


def _is_parser(name: str) -> bool:
    return name.rsplit(".", 1)[-1] in ("build_parser",) or name.endswith("_parser")


def _measure(select):
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).as_posix()
        for name, node in _functions(path):
            size = select(name, node)
            if size is not None:
                out[f"{rel}::{name}"] = size
    return out


def _check_ratchet(found: dict, allowed: dict, limit: int, what: str, table: str) -> None:
    over = {k: v for k, v in found.items() if v > limit}
    new = {k: v for k, v in over.items() if k not in allowed}
    grown = {k: (allowed[k], v) for k, v in over.items() if k in allowed and v > allowed[k]}
    stale = sorted(k for k in allowed if found.get(k, 0) <= limit)
    assert not new, f"{what} over {limit}: {new}; split them (or name the part that grew)"
    assert not grown, f"{what} grew past their listed size (listed, now): {grown}"
    assert not stale, f"now within {limit} or gone: remove {stale} from {table}"


def test_no_function_over_the_line_limit():
    found = _measure(lambda name, node: None if _is_parser(name) else node.end_lineno - node.lineno + 1)
    _check_ratchet(found, LONG_FUNCTIONS, MAX_FUNCTION_LINES, "functions with lines", "LONG_FUNCTIONS")


def _parameters(node: ast.FunctionDef) -> int:
    a = node.args
    return len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + bool(a.vararg) + bool(a.kwarg) - 1  # self


def test_no_constructor_over_the_parameter_limit():
    found = _measure(lambda name, node: _parameters(node) if name.endswith(".__init__") else None)
    _check_ratchet(found, WIDE_INITS, MAX_INIT_PARAMETERS, "__init__ methods with parameters", "WIDE_INITS")


#: Private callers of ``resolve_device`` allowed: the CLI turns its parsed ``--device`` into one.
DEVICE_RESOLVERS = {"torchrl_a2/pipeline/cli.py::_device"}


def _device_resolutions():
    """``path::qualified name`` of every function that calls ``resolve_device``, with its call count."""
    out: dict[str, int] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).as_posix()
        for name, node in _functions(path):
            calls = [n for n in ast.walk(node) if isinstance(n, ast.Call)
                     and getattr(n.func, "id", getattr(n.func, "attr", None)) == "resolve_device"]
            nested = {id(c) for child in ast.walk(node) if child is not node
                      and isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) for c in ast.walk(child)}
            own = [c for c in calls if id(c) not in nested]
            if own:
                out[f"{rel}::{name}"] = len(own)
    return out


def test_only_entry_points_resolve_the_device():
    found = _device_resolutions()
    assert found, "no resolve_device call found: the check reads nothing"
    private = sorted(k for k in found if k not in DEVICE_RESOLVERS
                     and any(part.startswith("_") and not part.startswith("__") for part in k.split("::")[1].split(".")))
    assert not private, f"private helpers resolve the device (take a resolved torch.device instead): {private}"
    twice = {k: v for k, v in found.items() if v > 1}
    assert not twice, f"the device resolved more than once in one function: {twice}"
