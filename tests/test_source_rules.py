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
