"""The layering of the package (docs/architecture.md), checked on the source with ``ast``.

Each rule names the folders it binds and what they may not import; a violation is reported with the
file, the line and the rule, so that the house cannot drift back. No module is imported here: the
check reads the files, so it runs in a fraction of a second and in the fast path.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("tdfh_rt", "hil", "firmware_bridge")
STDLIB = set(sys.stdlib_module_names)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path):
    """Yield (line, imported module, inside a function, source line) for every import of a file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    lines = path.read_text().splitlines()
    local = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            local.update(id(n) for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom)))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}:{node.lineno}: relative import (the package uses absolute ones)"
            mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in MODULES else mod for a in node.names]
        else:
            continue
        for t in targets:
            yield node.lineno, t, id(node) in local, lines[node.lineno - 1]


def _in(mod: str, *prefixes: str) -> bool:
    return any(mod == p or mod.startswith(p + ".") for p in prefixes)


# (the modules bound, the modules they must not import, why)
FORBIDDEN = [
    (("tdfh_rt.rt",), ("tdfh_rt.config", "tdfh_rt.cli", "tdfh_rt.sim", "tdfh_rt.sidecar", "tdfh_rt.design",
                       "tdfh_rt.logs", "tdfh_rt.daemon", "tdfh_rt.controllers"),
     "the real-time side gets built objects and a small settings object, never the config or the tools"),
    (("tdfh_rt.backends",), ("tdfh_rt.rt.loop", "tdfh_rt.sidecar", "tdfh_rt.cli", "tdfh_rt.daemon"),
     "a backend is bench I/O under the loop, it knows nothing of the loop or the processes around it"),
    (("tdfh_rt.sidecar",), ("tdfh_rt.rt", "tdfh_rt.daemon", "tdfh_rt.cli"),
     "the sidecar is another process: it reads records and commands, never the loop"),
    (("tdfh_rt.sim", "tdfh_rt.design", "tdfh_rt.logs"), ("tdfh_rt.daemon", "tdfh_rt.cli"),
     "the offline tools are libraries; the commands wrap them"),
    (("tdfh_rt",), ("hil",), "the controller never depends on its test bench"),
]
# modules that import only the standard library (and, for control/, numpy and scipy)
ONLY = [
    (("tdfh_rt.errors", "tdfh_rt.states", "tdfh_rt.rt.timing", "tdfh_rt.ipc"), {"tdfh_rt.errors", "tdfh_rt.states", "tdfh_rt.ipc"},
     set(), "leaves: importing them costs nothing and pulls nothing"),
    (("tdfh_rt.control",), {"tdfh_rt.control"}, {"numpy", "scipy"},
     "the control math is a pure library (PX4's rate_control pattern)"),
    (("firmware_bridge",), {"firmware_bridge"}, {"numpy", "can", "cantools"},
     "the firmware bridge is shared with the MCU side and imports nothing of the project"),
]
# who may parse arguments or print for the operator
CLI_ONLY = ("tdfh_rt.cli", "tdfh_rt.__main__", "hil")


def _violations(modules=None):
    out = []
    for name, path in (modules or MODULES).items():
        rel = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path.name
        for line, target, in_function, src in _imports(name, path):
            top = target.split(".")[0]
            for bound, banned, why in FORBIDDEN:
                if _in(name, *bound) and _in(target, *banned):
                    out.append(f"{rel}:{line}: imports {target} ({why})")
            for bound, own, libs, why in ONLY:
                if _in(name, *bound) and top not in STDLIB and top != "__future__" \
                        and not _in(target, *own) and top not in libs:
                    out.append(f"{rel}:{line}: imports {target} ({why})")
            if in_function and "# lazy:" not in src:
                out.append(f"{rel}:{line}: imports {target} inside a function without a '# lazy: reason'")
    return sorted(set(out))


#: what ``tdfh-rt run`` imports before its first tick, when its config was validated before
#: (``tdfh_rt.configcache``): pydantic and ``tdfh_rt.config`` only inside a function
NO_PYDANTIC_AT_IMPORT = ("tdfh_rt.configbase", "tdfh_rt.configcache", "tdfh_rt.controllers",
                         "tdfh_rt.daemon", "tdfh_rt.backends", "tdfh_rt.sidecar", "tdfh_rt.rt",
                         "tdfh_rt.ipc", "tdfh_rt.control", "tdfh_rt.cli.run", "tdfh_rt.cli.main")


def test_the_run_path_imports_no_pydantic_at_the_top_of_a_file():
    got = []
    for name, path in MODULES.items():
        if not _in(name, *NO_PYDANTIC_AT_IMPORT):
            continue
        for line, target, _, src in _imports(name, path):
            # an indented import runs later, if ever (in a function, under TYPE_CHECKING)
            if not src[:1].isspace() and _in(target, "pydantic", "tdfh_rt.config"):
                got.append(f"{path.relative_to(ROOT)}:{line}: imports {target} at the top (a run "
                           "whose config is cached must not import pydantic)")
    assert not got, "\n".join(got)


def test_every_import_respects_the_layers():
    got = _violations()
    assert not got, f"{len(got)} import(s) break the layering:\n" + "\n".join(got)


def test_there_is_no_import_circle():
    graph = {m: set() for m in MODULES}
    for name, path in MODULES.items():
        for _, target, _, _ in _imports(name, path):
            while target and target not in MODULES:
                target = target.rpartition(".")[0]
            # a package's __init__ is imported by its children: only edges between real modules count
            if target and target != name and not name.startswith(target + "."):
                graph[name].add(target)
    index, low, stack, on, circles, n = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not circles, f"import circles: {circles}"


def _calls(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
            yield node.lineno, "print()"
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            if "argparse" in names:
                yield node.lineno, "import argparse"


def test_only_the_command_line_parses_arguments_or_prints():
    got = [f"{path.relative_to(ROOT)}:{line}: {what}" for name, path in MODULES.items()
           if name.startswith("tdfh_rt") and not _in(name, *CLI_ONLY) for line, what in _calls(path)]
    assert not got, "outside tdfh_rt/cli/:\n" + "\n".join(got)


@pytest.mark.parametrize("bad, rule", [
    ("from tdfh_rt import config\n", "tdfh_rt.config"),
    ("def f():\n    import json\n", "inside a function"),
])
def test_the_checker_sees_a_violation(tmp_path, bad, rule):
    """The rules are not vacuous: a forbidden import planted in the real-time folder is reported."""
    path = tmp_path / "planted.py"
    path.write_text(bad)
    assert any(rule in v for v in _violations({"tdfh_rt.rt.planted": path}))
