"""The package layout's dependency rule, as the import graph of the source (docs/architecture.md).

Every import statement of every module is read with ``ast`` (those inside functions too,
not those under ``if TYPE_CHECKING:``), resolved to a layer, and held against ``ALLOWED``.
"""

from __future__ import annotations

import ast
import itertools
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Source folder -> the import name it is installed as (pyproject.toml's package-dir).
ROOTS = {"rtcore": "rtcore", "drivers": "rtcore.drivers", "sim_plant": "rtcore.sim_plant",
         "tools": "rtcore.tools"}

# Layer -> the other layers its modules may import (a layer imports its own modules freely).
# The kernel is rtcore's base modules (schema, records, jsonout) and the shipped config's
# data package; ``config`` is rtcore.config, the typed configuration of every section.
ALLOWED = {
    "kernel": set(),
    # The per-cycle maths as numba kernels: numbers and arrays in, nothing of rtcore's.
    "compiled": {"kernel"},
    "fuzzy": {"kernel"},
    "config": {"kernel", "fuzzy"},
    "runtime": {"kernel", "config"},
    "analysis": {"kernel", "config"},
    "planning": {"kernel", "config", "analysis"},
    "control": {"kernel", "config", "fuzzy", "runtime", "planning", "compiled"},
    "log": {"kernel", "config", "runtime", "analysis"},
    "drivers": {"kernel", "config", "runtime", "log"},
    "sim_plant": {"kernel", "config", "drivers", "compiled"},
    # Campaigns: the file, the Dask engine, the table and its statistics. What a run is
    # (config, scenario, commissioning, report) is the cli's, handed to the engine.
    "campaign": {"kernel", "sim_plant", "analysis"},
    "cli": {"kernel", "config", "fuzzy", "runtime", "planning", "control", "analysis", "log", "drivers",
            "sim_plant", "campaign", "compiled"},
}
ALLOWED["tools"] = {*ALLOWED["cli"], "cli"}
SUBPACKAGES = ("fuzzy", "runtime", "planning", "control", "analysis", "log", "cli", "drivers", "sim_plant", "tools",
               "campaign", "compiled")

# A module longer than this states in its docstring why it is one module.
MAX_LINES = 600


def layer(module: str) -> str | None:
    """The layer of an rtcore module name (None: not rtcore's)."""
    parts = module.split(".")
    if parts[0] != "rtcore":
        return None
    if len(parts) > 1 and parts[1] in SUBPACKAGES:
        return parts[1]
    return "config" if module == "rtcore.config" else "kernel"


def source_modules():
    """(module name, path) of every module of the installed distribution's packages."""
    for folder, name in ROOTS.items():
        for path in sorted((REPO / folder).rglob("*.py")):
            rel = path.relative_to(REPO / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            if folder == "tools" and parts and parts[0] == "vm":
                continue            # the VM runner: a stand-alone script, not installed
            yield ".".join([name, *parts]), path
    yield "rtcore.config_files", REPO / "config" / "__init__.py"


def _under_type_checking(node, parents) -> bool:
    return any(isinstance(p, ast.If) and "TYPE_CHECKING" in ast.unparse(p.test) for p in parents)


def imports_of(module: str, path: Path):
    """(imported module, line) for every import in the file; relative imports resolved."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]

    def walk(node, parents):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import) and not _under_type_checking(child, parents):
                for a in child.names:
                    yield a.name, child.lineno
            elif isinstance(child, ast.ImportFrom) and not _under_type_checking(child, parents):
                base = child.module or ""
                if child.level:
                    anchor = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join([*anchor, base] if base else anchor)
                yield base, child.lineno
                for a in child.names:          # `from rtcore import metrics`: a module too
                    yield f"{base}.{a.name}", child.lineno
            yield from walk(child, [*parents, child])

    yield from walk(tree, [])


MODULES = dict(source_modules())
KNOWN = set(MODULES)


def edges():
    for module, path in MODULES.items():
        for target, line in imports_of(module, path):
            if target in KNOWN or target.split(".")[0] == "rtcore":
                # `from pkg import name` where name is not a module: keep the package.
                while target not in KNOWN and "." in target:
                    target = target.rpartition(".")[0]
                yield module, target, f"{path.relative_to(REPO)}:{line}"


def test_every_import_follows_the_dependency_rule():
    bad = sorted({f"{where}: {src} ({layer(src)}) imports {dst} ({layer(dst)})"
                  for src, dst, where in edges()
                  if layer(dst) != layer(src) and layer(dst) not in ALLOWED[layer(src)]})
    assert not bad, "\n".join(bad)


def test_nothing_imports_the_source_folders_by_their_folder_names():
    # drivers, sim_plant and tools are installed under rtcore; a bare `import drivers` works
    # only from a checkout's root and would import a second copy.
    bad = [f"{path.relative_to(REPO)}:{line}: {target}"
           for module, path in [*MODULES.items(), *((p.stem, p) for p in (REPO / "tests").rglob("*.py"))]
           for target, line in imports_of(module, path)
           if target.split(".")[0] in ("drivers", "sim_plant", "tools")]
    assert not bad, "\n".join(bad)


def test_no_import_cycle_between_packages():
    graph: dict[str, set[str]] = {}
    for src, dst, _ in edges():
        a, b = layer(src), layer(dst)
        if a != b:
            graph.setdefault(a, set()).add(b)

    def reaches(a, b, seen=()):
        return any(n == b or (n not in seen and reaches(n, b, (*seen, n))) for n in graph.get(a, ()))

    cycles = [(a, b) for a, b in itertools.combinations(sorted(graph), 2) if reaches(a, b) and reaches(b, a)]
    assert not cycles


def test_the_rule_checker_sees_a_forbidden_import(tmp_path):
    # The checker itself: a module of the controller that imports the CAN backend is caught.
    p = tmp_path / "bad.py"
    p.write_text("def f():\n    from rtcore.drivers.can.backend import CanJointIO\n")
    found = [(t, layer(t)) for t, _ in imports_of("rtcore.control.bad", p)]
    assert ("rtcore.drivers.can.backend", "drivers") in found
    assert "drivers" not in ALLOWED["control"]


EVERY_FILE = {str(p.relative_to(REPO)): p for folder in (*ROOTS, "tests") for p in (REPO / folder).rglob("*.py")}


@pytest.mark.parametrize("name", sorted(EVERY_FILE))
def test_long_modules_say_why_they_are_one(name):
    path = EVERY_FILE[name]
    n = len(path.read_text().splitlines())
    if n > MAX_LINES:
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        assert "One module because" in doc, f"{path.relative_to(REPO)}: {n} lines and no reason in its docstring"


def test_the_wheel_installs_only_rtcore_and_its_commands_run_from_it(tmp_path):
    # pip install . as a user would: the wheel, unpacked into a folder of its own, run from
    # elsewhere with this environment's dependencies (the checkout is not on the path).
    import json
    import os
    import subprocess
    import sys
    import zipfile

    whl = tmp_path / "whl"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(whl), str(REPO)],
                   check=True, capture_output=True)
    (wheel,) = whl.glob("rtcore-*.whl")
    top = {n.split("/")[0] for n in zipfile.ZipFile(wheel).namelist()}
    assert top == {"rtcore", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)
    entry = (next(site.glob("rtcore-*.dist-info")) / "entry_points.txt").read_text()
    scripts = dict(line.split(" = ") for line in entry.splitlines() if " = " in line)
    assert set(scripts) == {"rtcore", "sim-plant", "rtlog"}
    env = dict(os.environ, PYTHONPATH=str(site))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    def run(target, *args):
        module, func = target.split(":")
        code = f"import sys; from {module} import {func} as m; sys.exit(m({list(args)!r}))"
        return subprocess.run([sys.executable, "-c", code], check=False, cwd=elsewhere, env=env, capture_output=True,
                              text=True, timeout=120)

    for name, target in scripts.items():
        r = run(target, "--help")
        assert r.returncode == 0 and "usage:" in r.stdout, (name, r.stderr)
    r = run(scripts["rtcore"], "sim", "--scenario", "ideal", "--duration", "0.2", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["cycles"] == 200
    probe = "import rtcore.drivers.base as b, rtcore.schema as s; print(b.__file__); print(s.CONFIG_DIR)"
    where = subprocess.run([sys.executable, "-c", probe], cwd=elsewhere, env=env,
                           capture_output=True, text=True, check=True).stdout.split()
    assert all(w.startswith(str(site)) for w in where), where


@pytest.mark.parametrize("modules, heavy", [
    # Loading a config imports no algorithm: none of the maths libraries behind them.
    (("rtcore.config", "rtcore.cli.main"), ("filterpy", "scipy", "toppra", "matplotlib", "mcap", "can")),
    # A command imports what it needs: the fault-tree evaluation needs no planner nor bus.
    (("rtcore.cli.fault_tree_cmd",), ("filterpy", "toppra", "mcap", "can")),
])
def test_modules_import_only_what_they_need(modules, heavy):
    import subprocess
    import sys

    code = (f"import sys, {', '.join(modules)}; "
            f"print(' '.join(m for m in {heavy!r} if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert loaded == []
