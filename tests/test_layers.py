"""The house's layering, checked at run time (import-linter checks it statically in ./scripts/test):
importing a kernel module loads no service, no orchestration and no CasADi; the UAV side never loads CasADi or
the edge; the sans-IO cores import no asyncio/socket and read no clock."""

import ast
import json
import pkgutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import uavedge

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("edge_service", "uav_agent", "netem_profiles", "experiments", "casadi")
KERNEL = sorted(f"uavedge.{m.name}" for m in pkgutil.iter_modules(uavedge.__path__))


def _sans_io_cores():
    """The one list of sans-IO cores: the import contract's in pyproject.toml."""
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    (contract,) = [c for c in contracts if "asyncio" in c.get("forbidden_modules", ())]
    return tuple(str(Path(*m.split("."))) + ".py" for m in contract["source_modules"])


SANS_IO_CORES = _sans_io_cores()
FILE_IO = {"read_text", "read_bytes", "write_text", "write_bytes"}
CLOCKS = {"time", "monotonic", "perf_counter", "process_time", "time_ns", "monotonic_ns", "perf_counter_ns"}


def _loaded_after(module: str) -> list[str]:
    code = f"import sys, json, {module}; print(json.dumps(sorted(sys.modules)))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_the_kernel_is_listed():
    assert {"uavedge.wire", "uavedge.model", "uavedge.missions", "uavedge.clock", "uavedge.telemetry"} <= set(KERNEL)


@pytest.mark.parametrize("module", KERNEL)
def test_a_kernel_module_loads_no_service_and_no_casadi(module):
    bad = [m for m in _loaded_after(module) if m.split(".")[0] in SERVICES]
    assert not bad, f"importing {module} loaded {bad}"


@pytest.mark.parametrize("module", ["uav_agent.cli", "uav_agent.client", "uav_agent.agent", "netem_profiles.cli"])
def test_the_uav_side_never_loads_casadi_or_the_edge(module):
    bad = [m for m in _loaded_after(module) if m.split(".")[0] in ("casadi", "edge_service")]
    assert not bad, f"importing {module} loaded {bad}"


def test_the_root_cli_loads_no_casadi():
    bad = [m for m in _loaded_after("experiments.cli") if m.split(".")[0] == "casadi"]
    assert not bad, bad


GROUP_MODULES = {"edge_service.cli", "uav_agent.cli", "netem_profiles.cli", "experiments.cli_scenario",
                 "experiments.cli_bench"}  # fmt: skip


@pytest.mark.parametrize(
    ("argv", "mounted"),
    [
        (["uav", "fly", "--help"], {"uav_agent.cli"}),
        (["edge", "serve", "--help"], {"edge_service.cli"}),
        (["keygen", "--help"], set()),
        (["--help"], GROUP_MODULES),
        (["nope"], GROUP_MODULES),  # not a group: the whole command, which says so
    ],
)
def test_the_root_cli_imports_only_the_group_it_runs(argv, mounted):
    code = (
        "import sys, json\nfrom experiments.cli import main\n"
        f"sys.argv = ['uavedge', *{argv!r}]\n"
        "try:\n    main()\nexcept SystemExit as e:\n    code = e.code\n"
        "print(json.dumps([code, sorted(sys.modules)]), file=sys.stderr)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    code, modules = json.loads(r.stderr.strip().splitlines()[-1])
    assert code == (2 if argv == ["nope"] else 0), r.stderr
    assert GROUP_MODULES & set(modules) == mounted
    if argv[0] in ("uav", "edge", "keygen"):
        assert argv[0] in r.stdout.split("Usage:")[1].split("\n")[0]  # its own usage line: uavedge uav fly ...


@pytest.mark.parametrize("path", SANS_IO_CORES)
def test_a_sans_io_core_imports_no_io_and_reads_no_clock(path):
    tree = ast.parse((ROOT / path).read_text(), path)
    problems = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name.split(".")[0] for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [(node.module or "").split(".")[0]]
        else:
            names = []
        problems += [f"line {node.lineno}: imports {n}" for n in names if n in ("asyncio", "socket", "time")]
        if isinstance(node, ast.Attribute) and node.attr in CLOCKS and getattr(node.value, "id", "") == "time":
            problems.append(f"line {node.lineno}: reads time.{node.attr}")
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "open":
            problems.append(f"line {node.lineno}: opens a file")
        if isinstance(node, ast.Attribute) and node.attr in FILE_IO:
            problems.append(f"line {node.lineno}: {node.attr}")
    assert not problems, f"{path}: " + "; ".join(problems)
