"""The house keeps its shape: small functions, no import circle (inside a folder or across), and one list of the
sans-IO cores (the import contract's, in pyproject.toml) that mypy's strictness covers and the layer test reads."""

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("uavedge", "edge_service", "uav_agent", "netem_profiles", "experiments")
MAX_BODY = 80  # lines of a function's body (its signature, typer options included, aside)
COMMAND_BODY = {"uav_agent/cli.py": {"fly": 60}, "edge_service/cli.py": {"serve_command": 60}}


def _modules():
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT)
            name = ".".join(rel.with_suffix("").parts)
            yield name.removesuffix(".__init__"), rel, ast.parse(path.read_text(), str(rel))


def _body_lines(fn):
    body = fn.body
    if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant):
        body = body[1:]  # the docstring
    if not body:
        return 0
    return body[-1].end_lineno - body[0].lineno + 1


def test_no_function_body_is_longer_than_80_lines_and_the_commands_are_under_60():
    long = []
    for _, rel, tree in _modules():
        limits = COMMAND_BODY.get(str(rel), {})
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n, limit = _body_lines(node), limits.get(node.name, MAX_BODY)
                if n > limit:
                    long.append(f"{rel}:{node.lineno} {node.name}: {n} lines (at most {limit})")
    assert not long, "\n".join(long)


def _imports(name, tree):
    """Every project module ``name`` imports, at the top or inside a function (lazily)."""
    out = set()
    pkg = name if (ROOT / Path(*name.split(".")) / "__init__.py").exists() else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}
    return out


def test_no_import_circle_anywhere():
    mods = {name: tree for name, _, tree in _modules()}
    graph = {name: {m for m in _imports(name, tree) if m in mods and m != name} for name, tree in mods.items()}
    # a package's __init__ importing its own modules is how a package shows them; not a circle of the house
    for name in graph:
        graph[name] = {m for m in graph[name] if not name.startswith(m + ".")}
    seen, stack, circles = set(), [], []

    def visit(n):
        seen.add(n)
        stack.append(n)
        for m in graph[n]:
            if m in stack:
                circles.append(" -> ".join([*stack[stack.index(m) :], m]))
            elif m not in seen:
                visit(m)
        stack.pop()

    for n in sorted(graph):
        if n not in seen:
            visit(n)
    assert not circles, "\n".join(circles)


def _pyproject():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def sans_io_cores():
    """The one list: the sources of the import contract that forbids asyncio, sockets and clocks."""
    (contract,) = [
        c for c in _pyproject()["tool"]["importlinter"]["contracts"] if "asyncio" in c.get("forbidden_modules", ())
    ]
    return contract["source_modules"]


def test_mypy_is_strict_on_every_module_so_every_core_is_covered():
    mypy = _pyproject()["tool"]["mypy"]
    for flag in ("disallow_untyped_defs", "disallow_incomplete_defs", "disallow_any_generics", "warn_return_any"):
        assert mypy.get(flag) is True, flag  # global: no per-module list to keep beside the cores'
    for override in mypy.get("overrides", []):
        assert not any(override.get(flag) is False for flag in ("disallow_untyped_defs", "disallow_any_generics"))


def test_the_sans_io_cores_are_the_algorithms_and_the_adapters():
    cores = set(sans_io_cores())
    must = {
        "uav_agent.agent",
        "uav_agent.switch",
        "uav_agent.kpi",
        "uav_agent.pid",
        "uav_agent.plan",
        "uav_agent.peers",
        "uav_agent.fallback",
        "uav_agent.vehicles.mavlink",
        "uav_agent.vehicles.crazyflie",
        "uav_agent.vehicles.sim",
        "edge_service.core",
        "edge_service.session",
        "edge_service.estimator",
        "netem_profiles.engine",
        "netem_profiles.link",
        "uavedge.missions",
        "uavedge.clock",
    }
    assert must <= cores, must - cores
    for name in cores:
        assert (ROOT / Path(*name.split("."))).with_suffix(".py").is_file(), name


def test_the_wheel_packages_every_package_folder():
    """pyproject's package list finds every folder with an __init__.py (the images install the wheel: a
    subpackage left out of it once made every container exit on its first import)."""
    from setuptools import find_namespace_packages

    find = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    found = set(find_namespace_packages(str(ROOT), include=find["include"]))
    folders = {
        ".".join(p.parent.relative_to(ROOT).parts) for pkg in PACKAGES for p in (ROOT / pkg).rglob("__init__.py")
    }
    assert folders, "no package found"
    assert folders <= found, f"left out of the wheel: {sorted(folders - found)}"
