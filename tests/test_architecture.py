"""The architecture as a checked contract: which package may import which.

The layers, top to bottom (a module may import its own package and anything below):

    vispos.cli                                    argument parsing, one module per command
    vispos.daemon  vispos.offline  vispos.setup   the shells: on the vessel, on logs, before leaving,
    vispos.sitl                                   in the loop with an autopilot
    vispos.pipeline                               frames -> observations -> fixes -> filter
    vispos.vision  vispos.fixes  vispos.filters  vispos.bridges  vispos.io  vispos.simulator
    vispos.geometry                               rigs, cameras, rotations (pure maths)
    vispos.rig_json                               a recording's rig.json <-> the configuration
    vispos.config                                 the validated configuration (pydantic)
    vispos.validity                               is a Fix record well-formed
    vispos.records  vispos.errors  vispos.progress  vispos.files  vispos.models   records, errors, utilities

Within the middle layer the stages follow the data and may not reach sideways except
as ALLOWED lists; on top of that the rules the design states (FORBIDDEN): the filter
never imports vision, io, bridges, offline or the simulator; the bridges never import
the filter; the simulator never imports the CLI or the offline tools.

import-linter would express the same, but its graph (grimp) cannot see ``vispos.filters``
and ``vispos.bridges``, which setuptools maps from the top-level ``filters/`` and
``bridges/`` folders; this reads the source files with ``ast`` instead, every import
statement including those inside functions.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {"vispos": ROOT / "vispos", "vispos.filters": ROOT / "filters",
           "vispos.bridges": ROOT / "bridges"}

LAYERS: list[set[str]] = [
    {"vispos.cli"},
    {"vispos.daemon", "vispos.offline", "vispos.setup", "vispos.sitl"},
    {"vispos.pipeline"},
    {"vispos.vision", "vispos.fixes", "vispos.filters", "vispos.bridges", "vispos.io",
     "vispos.simulator"},
    {"vispos.geometry"},
    {"vispos.rig_json"},
    {"vispos.config"},
    {"vispos.validity"},
    {"vispos.records", "vispos.errors", "vispos.progress", "vispos.files", "vispos.models", "vispos"},
]

# Sideways or upward imports that are part of the design, each with its reason.
ALLOWED: dict[tuple[str, str], str] = {
    ("vispos.fixes", "vispos.filters.gating"):
        "the consistency checks' chi-square limits are the gate's (one quantile function)",
    ("vispos.io", "vispos.daemon.config"):
        "a live source is built from its config section, which the daemon section holds",
    ("vispos.config", "vispos.daemon.config"):
        "the daemon's section of the one config model (pure pydantic)",
    ("vispos.config", "vispos.rig_json"):
        "load_config reads a rig.json as well as a YAML file (one entry point for a config path)",
    ("vispos.config", "vispos.vision.dictionaries"):
        "the ArUco dictionary names the config validates against (pure data)",
    ("vispos.simulator", "vispos.io"):
        "the simulator writes recordings with the recording reader's column lists",
    ("vispos.offline", "vispos.cli"):
        "the held-out rehearsal (offline/degrade.py) runs the commands as a user would",
    ("vispos.daemon", "vispos.io"): "the daemon reads live sources",
}

FORBIDDEN: list[tuple[str, set[str], str]] = [
    ("vispos.filters", {"vispos.vision", "vispos.io", "vispos.bridges", "vispos.offline",
                        "vispos.simulator", "vispos.fixes"},
     "the filter takes Fix records and arrays only"),
    ("vispos.bridges", {"vispos.filters"}, "bridges send NavEstimate records, whatever made them"),
    ("vispos.simulator", {"vispos.cli", "vispos.offline"},
     "the simulator renders; scoring and driving commands live in offline/ and bench/"),
]


def modules() -> dict[str, Path]:
    """Every module of the package: dotted name -> source file."""
    out = {}
    for pkg, base in SOURCES.items():
        for p in sorted(base.rglob("*.py")):
            parts = [x for x in p.relative_to(base).with_suffix("").parts if x != "__init__"]
            out[".".join([pkg, *parts])] = p
    return out


def imports_of(name: str, path: Path) -> set[str]:
    """The vispos modules (or names in them) one source file imports, relative ones resolved."""
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}
    return {m for m in out if m == "vispos" or m.startswith("vispos.")}


def unit(module: str, known: dict[str, Path]) -> str | None:
    """The layer unit (top-level part of the package) a module or imported name belongs to."""
    parts = module.split(".")
    if parts[:2] in (["vispos", "filters"], ["vispos", "bridges"]) or len(parts) == 1:
        return ".".join(parts[:2])
    head = ".".join(parts[:2])
    return head if head in known or any(k.startswith(head + ".") for k in known) else "vispos"


def layer_of(u: str) -> int:
    for k, group in enumerate(LAYERS):
        if u in group:
            return k
    raise AssertionError(f"{u} is in no layer: add it to LAYERS in tests/test_architecture.py")


def allowed(src_unit: str, target: str) -> bool:
    return any(src_unit == a and (target == b or target.startswith(b + ".")) for a, b in ALLOWED)


def violations(graph: dict[str, set[str]], known: dict[str, Path]) -> list[str]:
    """Layer and FORBIDDEN violations of an import graph (module -> modules it imports)."""
    out = []
    for src, targets in sorted(graph.items()):
        su = unit(src, known)
        for t in sorted(targets):
            tu = unit(t, known)
            if tu == su:
                continue
            for f_src, f_targets, why in FORBIDDEN:
                if su == f_src and tu in f_targets:
                    out.append(f"{src} imports {t}: forbidden ({why})")
            if layer_of(tu) <= layer_of(su) and not allowed(su, t):
                side = "a sibling" if layer_of(tu) == layer_of(su) else "a higher layer"
                out.append(f"{src} imports {t}: {tu} is {side} of {su}")
    return out


@pytest.fixture(scope="module")
def graph():
    known = modules()
    return {m: imports_of(m, p) for m, p in known.items()}, known


def test_every_package_keeps_to_its_layer_and_the_stated_rules(graph):
    g, known = graph
    assert violations(g, known) == []


def test_every_allowed_exception_is_still_needed(graph):
    """An exception nothing uses any more is a rule nobody checks: remove it."""
    g, known = graph
    used = {(a, b) for (a, b) in ALLOWED
            for src, targets in g.items() if unit(src, known) == a
            for t in targets if t == b or t.startswith(b + ".")}
    assert set(ALLOWED) - used == set()


@pytest.mark.parametrize("src, target, why", [
    ("vispos.filters.ekf", "vispos.vision.detection", "forbidden"),
    ("vispos.filters.ekf", "vispos.fixes.maker", "forbidden"),
    ("vispos.bridges.mavlink", "vispos.filters.ekf", "forbidden"),
    ("vispos.simulator.render", "vispos.offline.faults", "forbidden"),
    ("vispos.simulator.render", "vispos.cli", "forbidden"),
    ("vispos.geometry", "vispos.pipeline", "a higher layer"),
    ("vispos.vision.detection", "vispos.fixes.maker", "a sibling"),
])
def test_the_contract_fails_when_broken(graph, src, target, why):
    """The checker itself: an import against the rules added to the real graph is reported."""
    g, known = graph
    broken = {k: set(v) for k, v in g.items()}
    broken[src].add(target)
    found = [v for v in violations(broken, known) if v.startswith(f"{src} imports {target}:")]
    assert found and why in found[0], found


def test_no_fix_is_changed_after_it_is_made():
    """A Fix is frozen, and its ``extra`` flags are set when it is made (a copy with more
    flags: vispos.fixes.frame.flagged), never written into afterwards: the filter, the logs
    and the ROI tracker may hold the same record. No ``<x>.extra[...] = ...``,
    ``<x>.extra.update(...)`` or ``.setdefault``/``.pop`` on an attribute ``extra``."""
    found = []
    for root in SOURCES.values():
        for path in root.rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                targets = node.targets if isinstance(node, ast.Assign) else \
                    [node.target] if isinstance(node, ast.AugAssign) else []
                for t in targets:
                    if (isinstance(t, ast.Subscript) and isinstance(t.value, ast.Attribute)
                            and t.value.attr == "extra"):
                        found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
                if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                        and node.func.attr in ("update", "setdefault", "pop", "clear")
                        and isinstance(node.func.value, ast.Attribute) and node.func.value.attr == "extra"):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert found == []
