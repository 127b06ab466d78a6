"""The layout's rules, read from the source: who imports whom, and no import cycle between modules.

Every import counts, module-level or inside a function (a cycle through a lazy import is still a
cycle a reader has to untangle).
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("agents", "sim_server", "protocol", "launch")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def _imports(path: Path, known: set[str]) -> set[str]:
    """The project modules ``path`` imports (``from pkg import mod`` resolved to ``pkg.mod`` where it is one)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] in PACKAGES)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0 \
                and node.module.split(".")[0] in PACKAGES:
            subs = {f"{node.module}.{a.name}" for a in node.names} & known
            out.update(subs or {node.module})
    return {m for m in out if m in known}


@cache  # the tree does not change during a test session: parsed once for every rule
def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {m: _imports(p, known) - {m} for m, p in mods.items()}


def test_agents_and_sim_server_never_import_each_other_and_protocol_imports_neither():
    bad = []
    for m, deps in _graph().items():
        top = m.split(".")[0]
        for d in deps:
            dtop = d.split(".")[0]
            if (top, dtop) in {("agents", "sim_server"), ("sim_server", "agents")} or \
                    (top in ("agents", "sim_server", "protocol") and dtop == "launch") or \
                    (top == "protocol" and dtop in ("agents", "sim_server")):
                bad.append(f"{m} -> {d}")
    assert not bad, bad


def test_protocol_plumbing_imports_only_protocol_contracts():
    bad = [f"{m} -> {d}" for m, deps in _graph().items() if m.startswith("protocol.plumbing")
           for d in deps if not d.startswith("protocol")]
    assert not bad, bad


def test_no_import_cycle_between_modules():
    graph = _graph()
    # package __init__ modules re-exporting their children are not edges back up
    cycles = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, cycles


def _private_imports(path: Path, own: str) -> list[str]:
    """Underscore names ``path`` imports from another module, and underscore modules of another package."""
    bad = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 \
                and node.module.split(".")[0] in PACKAGES:
            modules = [node.module]
            bad += [f"{node.module}.{a.name}" for a in node.names if a.name.startswith("_")]
        elif isinstance(node, ast.Import):
            modules = [a.name for a in node.names if a.name.split(".")[0] in PACKAGES]
        else:
            continue
        bad += [m for m in modules if m.split(".")[0] != own and any(p.startswith("_") and p != "__main__"
                                                                       for p in m.split("."))]
    return bad


def test_no_module_imports_another_modules_private_names():
    """An underscore name stays in its module (an underscore module in its package): what is shared is public."""
    files = [p for pkg in (*PACKAGES, "tests") for p in (ROOT / pkg).rglob("*.py")]
    bad = {str(p.relative_to(ROOT)): b for p in files if (b := _private_imports(p, p.relative_to(ROOT).parts[0]))}
    assert not bad, bad


def test_no_positional_gain_arrays_in_agents():
    """Gains reach the kernels as named records (agents.jit.record), never as ``prm[0]``, ``prm[1]``, ..."""
    hits = [f"{p.relative_to(ROOT)}:{n}" for p in (ROOT / "agents").rglob("*.py")
            for n, line in enumerate(p.read_text().splitlines(), 1) if "prm[" in line]
    assert not hits, hits


def test_the_kernel_cache_is_keyed_by_every_kernel_source(tmp_path):
    """numba checks only a kernel's own file, but the step kernels inline the equations of other files: the
    cache folder is named for every kernel module together, so editing one equation recompiles its users."""
    import os
    import shutil

    import numba

    from agents.jit import kernel_sources_key
    for f in (ROOT / "agents").glob("*.py"):
        shutil.copy(f, tmp_path)
    key = kernel_sources_key(tmp_path)
    assert key == kernel_sources_key(ROOT / "agents")
    if not os.environ.get("NUMBA_CACHE_DIR"):
        assert numba.config.CACHE_DIR.endswith(f"kernels-{key}")
    (tmp_path / "runtime.py").write_text("# no kernel in it\n")
    assert kernel_sources_key(tmp_path) == key
    tracking = tmp_path / "tracking.py"
    tracking.write_text(tracking.read_text().replace("_HOLD_TOL = 1e-12", "_HOLD_TOL = 1e-11"))
    assert kernel_sources_key(tmp_path) != key


def test_the_graph_sees_the_modules_it_checks():
    graph = _graph()
    assert "launch.engines.inprocess" in graph and "agents.follower" in graph
    assert "agents.controllers" in graph["launch.engines.inprocess"]
