"""The package's layering, read from the source (ast; nothing is imported or run).

Every module of `adaptive_jax` belongs to a layer; a module imports only from its own layer or
the ones below (the order below, which is the data flow of docs/architecture.md), the module
graph has no cycle, every import is at the top of its module (none inside a function, where a
cycle or an upward dependency hides), and no module uses another module's private (`_name`)
names: what two modules share has a home of its own (`_numerics`, `_result`, public names of
a private module).

`ALLOWED` lists the violations that stand today in files whose owners are changing them; each
entry says why it stands. The list is meant to shrink: an entry that no longer matches fails
the test, so it is removed as soon as its violation is.
"""

import ast
import pathlib

import pytest

import adaptive_jax

PACKAGE = pathlib.Path(adaptive_jax.__file__).parent

# lowest first; a module may import its own layer and the layers before it
LAYERS = (
    ("core", ("_numerics", "_result", "_jsonio", "_progress", "_version", "_devices")),
    ("models", ("_models",)),
    ("kalman", ("_kalman", "_filter")),
    ("grids", ("_grid",)),
    ("bank", ("bank",)),
    ("refine", ("refinement",)),
    (
        "analysis",
        ("error_analysis", "adaptive_kf", "baselines", "montecarlo", "identify"),
    ),
    ("applications", ("apps", "__main__")),
    ("package", ("__init__",)),
)

# (kind, importer, imported name or module): the violations that stand today, with why
ALLOWED = {
    # pyplot is imported when a figure is drawn, after the backend has been chosen
    ("inside_function", "apps.plotting", "matplotlib.pyplot"),
}


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(PACKAGE).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" and len(rel.parts) > 1 else rel.parts
    return ".".join(parts)


def _layer(module: str) -> int:
    head = module.split(".")[0]
    for rank, (_, members) in enumerate(LAYERS):
        if head in members:
            return rank
    raise AssertionError(f"module {module!r} is in no layer: add it to LAYERS")


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute name (inside the package, without `adaptive_jax.`) of a relative import."""
    if node.level == 0:
        name = node.module or ""
        return (
            name.removeprefix("adaptive_jax").lstrip(".")
            if name.startswith("adaptive_jax")
            else "!" + name
        )
    base = module.split(".") if module != "__init__" else []
    if not is_package:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
    return ".".join([*base, *([node.module] if node.module else [])])


def _scan():
    """Per module: its imports [(target, names, inside_function)] and the private attributes
    it reads from modules of the package it imported under an alias."""
    modules = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        mod = _module_name(path)
        is_package = path.name == "__init__.py"
        tree = ast.parse(path.read_text(), filename=str(path))
        funcs = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)]
        inner = {id(n) for f in funcs for n in ast.walk(f) if n is not f}
        imports, aliases = [], {}
        for node in ast.walk(tree):
            inside = id(node) in inner
            if isinstance(node, ast.Import):
                for a in node.names:
                    target = (
                        a.name.removeprefix("adaptive_jax").lstrip(".")
                        if a.name.split(".")[0] == "adaptive_jax"
                        else "!" + a.name
                    )
                    imports.append((target, (), inside))
            elif isinstance(node, ast.ImportFrom):
                target = _resolve(mod, is_package, node)
                names = tuple(a.name for a in node.names)
                if target == "" or not target.startswith("!"):
                    # `from . import x` / `from .apps import north_finding`: modules
                    for a in node.names:
                        sub = f"{target}.{a.name}".lstrip(".")
                        if (PACKAGE / sub.replace(".", "/")).with_suffix(".py").exists() or (
                            PACKAGE / sub.replace(".", "/")
                        ).is_dir():
                            aliases[a.asname or a.name] = sub
                imports.append((target, names, inside))
        private_attrs = {
            f"{aliases[n.value.id]}.{n.attr}"
            for n in ast.walk(tree)
            if isinstance(n, ast.Attribute)
            and isinstance(n.value, ast.Name)
            and n.value.id in aliases
            and n.attr.startswith("_")
            and not n.attr.startswith("__")
        }
        modules[mod] = (imports, private_attrs)
    return modules


MODULES = _scan()


def _same_subpackage(a: str, b: str) -> bool:
    """Both modules in one subpackage (e.g. `identify.grids` and `identify.spectra`): its
    private names are the subpackage's own, shared by its modules."""
    return "." in a + b and a.split(".")[0] == b.split(".")[0]


def _violations(modules=None):
    """The violations in `modules` (default: the package as scanned)."""
    mods = MODULES if modules is None else modules
    found = set()
    graph = {m: set() for m in mods}
    for mod, (imports, private_attrs) in mods.items():
        for target, names, inside in imports:
            external = target.startswith("!")
            name = target[1:] if external else target
            if inside:
                found.add(("inside_function", mod, name or "__init__"))
            if external:
                continue
            targets = []
            if name == "":
                targets = [n for n in names if n in mods] or ["__init__"]
            elif name in mods or any(m.startswith(name + ".") for m in mods):
                sub = [f"{name}.{n}" for n in names if f"{name}.{n}" in mods]
                targets = sub or [name]
            for t in targets:
                if t == mod:
                    continue
                graph[mod].add(t)
                if _layer(t) > _layer(mod):
                    found.add(("upward", mod, t))
                for n in names:
                    is_module = f"{name}.{n}".lstrip(".") in mods  # `from . import _kalman`
                    if n.startswith("_") and not n.startswith("__") and not is_module:
                        if not _same_subpackage(mod, t):
                            found.add(("private", mod, f"{t}.{n}"))
        for attr in private_attrs:
            if not _same_subpackage(mod, attr.rsplit(".", 1)[0]):
                found.add(("private", mod, attr))
    # cycles: every pair of modules that reach each other
    reach = {}
    for m in graph:
        seen, todo = set(), list(graph[m])
        while todo:
            n = todo.pop()
            if n in seen or n not in graph:
                continue
            seen.add(n)
            todo.extend(graph[n])
        reach[m] = seen
    for a in graph:
        for b in reach[a]:
            if a < b and a in reach.get(b, ()):
                found.add(("cycle", a, b))
    return found


VIOLATIONS = _violations()


@pytest.mark.parametrize("kind", ["upward", "cycle", "inside_function", "private"])
def test_no_new_layer_violations(kind):
    new = sorted(v for v in VIOLATIONS - ALLOWED if v[0] == kind)
    assert not new, f"{kind} imports outside the allow-list: {new}"


def test_allow_list_has_no_stale_entries():
    """An allowed violation that is gone must leave the list (so the list only shrinks)."""
    stale = sorted(ALLOWED - VIOLATIONS)
    assert not stale, f"fixed, remove from ALLOWED: {stale}"


def test_every_module_has_a_layer():
    for mod in MODULES:
        _layer(mod)


def test_the_check_sees_violations():
    """The scan is not vacuous: it finds the allowed violations that stand today, and an
    upward import, a function-level import and a private name in a synthetic module."""
    assert ("inside_function", "apps.plotting", "matplotlib.pyplot") in VIOLATIONS
    src = (
        "import os\n\ndef f():\n    from .apps.cli import main\n    from .bank.step import _kadd\n"
    )
    tree = ast.parse(src)
    funcs = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)]
    inner = [n for n in ast.walk(funcs[0]) if isinstance(n, ast.ImportFrom)]
    resolved = [_resolve("_models", False, n) for n in inner]
    assert resolved == ["apps.cli", "bank.step"]
    # the same imports as a module map: the check reports all three kinds for them
    synthetic = {
        "_models": ([(resolved[0], ("main",), True), (resolved[1], ("_kadd",), True)], set()),
        "apps.cli": ([], set()),
        "bank.step": ([], set()),
    }
    found = _violations(synthetic)
    assert ("upward", "_models", "apps.cli") in found
    assert ("inside_function", "_models", "bank.step") in found
    assert ("private", "_models", "bank.step._kadd") in found


def test_help_lists_the_public_api():
    """`help(adaptive_jax)` shows every public name (the module docstring lists them by
    layer), and `adaptive_jax.refinement` is the refine layer's module."""
    doc = adaptive_jax.__doc__
    public = [n for n in dir(adaptive_jax) if not n.startswith("_")]
    modules = {"refinement"} | {n for n in public if n in MODULES or n.split(".")[0] in MODULES}
    missing = [n for n in public if n not in modules and n not in doc]
    assert not missing, f"public names missing from the package docstring: {missing}"
    assert adaptive_jax.refinement.run_refined is adaptive_jax.run_refined
    assert callable(adaptive_jax.refine)  # the function; the module is `refinement`
