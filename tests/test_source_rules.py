"""Rules the source keeps: nothing that loads or runs code from data (a package must never run code)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# Spelled in pieces so this file does not match itself.
FORBIDDEN = [re.compile(p) for p in (r"\bpick" + r"le\b", r"\bcPick" + r"le\b", r"allow_pick" + r"le",
                                     r"(?<![\w.])ev" + r"al\(", r"(?<![\w.])ex" + r"ec\(", r"\bmarsh" + r"al\b",
                                     r"\bshel" + r"ve\b", r"torch\.lo" + r"ad\(")]


def test_no_code_loading_constructs_in_the_source():
    files = [p for d in ("backend", "blender_addon", "shader_nodes", "tools", "tests", "bench")
             for p in (ROOT / d).rglob("*") if p.suffix in (".py", ".osl", ".toml")]
    assert len(files) > 10
    hits = [f"{f.relative_to(ROOT)}:{i}: {line.strip()}" for f in files
            for i, line in enumerate(f.read_text(errors="replace").splitlines(), 1)
            if any(p.search(line) for p in FORBIDDEN)]
    assert not hits, "\n".join(hits)


LIBRARY = ROOT / "backend" / "tvbtf"
# The pipeline's direction: acquisition and compression work on real footage alone, so they
# never reach for the simulator or for the quality measures (which may import anything).
FORBIDDEN_IMPORTS = {"acquisition": {"simulation", "quality", "render"},
                     "compression": {"simulation", "quality", "render"},
                     "common": {"acquisition", "compression", "simulation", "quality", "render", "package"},
                     "package": {"acquisition", "compression", "simulation", "quality", "render"}}


def library_imports(path: Path, text: str | None = None) -> set[str]:
    """The tvbtf modules a library file imports (absolute and relative, at any depth in the
    file), as dotted names below tvbtf: {'simulation.simulate', 'common', ...}."""
    import ast

    own = list(path.relative_to(LIBRARY).with_suffix("").parts)
    found = set()
    for node in ast.walk(ast.parse(path.read_text() if text is None else text, str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = own[:len(own) - node.level]
                name = ".".join(base + ([node.module] if node.module else []))
                found |= {name} if node.module else {f"{name}.{a.name}".strip(".") for a in node.names}
            elif node.module and node.module.split(".")[0] == "tvbtf":
                found.add(node.module.partition(".")[2])
                if node.module == "tvbtf":
                    found |= {a.name for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name.partition(".")[2] for a in node.names if a.name.split(".")[0] == "tvbtf"}
    return {f for f in found if f}


def test_library_imports_follow_the_pipeline():
    checked = 0
    bad = []
    for group, forbidden in FORBIDDEN_IMPORTS.items():
        files = sorted((LIBRARY / group).glob("*.py"))
        assert files, group
        for f in files:
            checked += 1
            hits = {m for m in library_imports(f) if m.split(".")[0] in forbidden}
            if hits:
                bad.append(f"{f.relative_to(ROOT)} imports {sorted(hits)}")
    assert checked >= 20
    assert not bad, "\n".join(bad)


def test_import_rule_sees_every_kind_of_import():
    """The checker itself: top-level, function-level, relative and absolute imports are found."""
    text = ("from ..simulation.simulate import load_ground_truth\n"
            "def f():\n    from tvbtf.quality import evaluate\n    import tvbtf.simulation.materials\n"
            "from .. import quality\nfrom .footage import Footage\n")
    found = library_imports(LIBRARY / "acquisition" / "probe.py", text)
    assert found == {"simulation.simulate", "quality", "simulation.materials", "acquisition.footage"}


def test_the_xdist_groups_take_effect(request):
    """`make test` runs -n 2 --dist loadgroup so that each heavy session fixture is built on one
    worker only (conftest.pytest_collection_modifyitems). pytest-xdist schedules by a group
    suffix it writes into the node id; where that write is lost (pytest 9.2 with xdist 3.8) the
    tests are spread one by one and every fixture is built twice, with no other symptom."""
    import pytest

    if not getattr(request.config.option, "loadgroup", False):
        pytest.skip("not run under pytest-xdist's --dist loadgroup")
    group = next(request.node.iter_markers("xdist_group")).args[0]
    assert request.node.nodeid.endswith("@" + group), request.node.nodeid
