"""The layers of docs/architecture.md hold: no module imports a layer above its own (checked on the source,
imports inside functions included)."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "orchard_yield"
BASE = {"errors", "labels", "cloud", "__init__"}
ALLOWED = {  # layer -> the layers it may import (besides itself and BASE)
    "errors": set(), "labels": set(), "cloud": set(), "__init__": set(),
    "runtime": set(),
    "io": {"runtime"},
    "geometry": {"runtime"},
    "nn": {"geometry", "io", "runtime"},
    "photogrammetry": {"geometry", "io", "runtime"},
    "config": {"photogrammetry", "runtime"},  # scale_from is parsed by photogrammetry.georef; YAML by runtime
    "orchard": {"config", "geometry", "io", "runtime"},
    "synth": {"geometry", "io", "runtime"},
    "stages": {"config", "geometry", "io", "nn", "orchard", "photogrammetry", "runtime"},
    "pipeline": {"config", "io", "photogrammetry", "runtime", "stages"},
    "training": {"config", "geometry", "io", "nn", "orchard", "runtime", "stages", "synth"},
    "cli": None,  # the top: anything
}  # fmt: skip


def _layer(path: Path) -> str:
    rel = path.relative_to(PKG)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def test_no_module_imports_a_higher_layer():
    bad = []
    for p in sorted(PKG.rglob("*.py")):
        layer = _layer(p)
        assert layer in ALLOWED, f"{p}: a new top-level module or folder; add it to docs/architecture.md and here"
        ok = ALLOWED[layer]
        if ok is None:
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("orchard_yield"):
                parts = node.module.split(".")
                target = parts[1] if len(parts) > 1 else "__init__"
                if target != layer and target not in BASE and target not in ok:
                    bad.append(f"{p.relative_to(PKG)}:{node.lineno} ({layer}) imports {node.module}")
            elif isinstance(node, ast.ImportFrom) and node.level > 0:
                bad.append(f"{p.relative_to(PKG)}:{node.lineno}: relative import (the package uses absolute ones)")
    assert not bad, "\n".join(bad)
