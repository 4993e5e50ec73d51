"""The code base's measurable house rules: function length, import cycles, package size, and docs and
docstrings that describe the product rather than the history of its development.

Each rule has a KNOWN set of the places that break it today. A KNOWN set must only shrink: a new
offender fails its test, and so does an entry that no longer offends (remove it from the set).
"""
from __future__ import annotations

import ast
import fnmatch
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "ufm_coreg"

# --------------------------------------------------------------------------------------------------
# (a) function length
# --------------------------------------------------------------------------------------------------

MAX_FUNCTION_LINES = 120
#: (file, qualified name) of the functions over MAX_FUNCTION_LINES today; this set must only shrink
KNOWN_LONG_FUNCTIONS: set[tuple[str, str]] = set()


def python_files(*folders: Path) -> list[Path]:
    return sorted(p for folder in folders for p in folder.rglob("*.py") if "__pycache__" not in p.parts)


def function_lengths(path: Path) -> dict[str, int]:
    """Qualified name (``Class.method``, ``outer.inner``) -> lines, decorators excluded, of every
    function in ``path``."""
    out: dict[str, int] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = prefix + child.name
                if not isinstance(child, ast.ClassDef):
                    out[name] = child.end_lineno - child.lineno + 1
                visit(child, name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(path.read_text(encoding="utf-8")), "")
    return out


def long_functions(limit: int = MAX_FUNCTION_LINES) -> dict[tuple[str, str], int]:
    found = {}
    for p in python_files(PACKAGE, ROOT / "qgis_plugin"):
        for name, lines in function_lengths(p).items():
            if lines > limit:
                found[(p.relative_to(ROOT).as_posix(), name)] = lines
    return found


def test_no_function_is_longer_than_120_lines():
    found = long_functions()
    new = {k: v for k, v in found.items() if k not in KNOWN_LONG_FUNCTIONS}
    assert not new, f"functions over {MAX_FUNCTION_LINES} lines (split them into named steps): {new}"
    fixed = KNOWN_LONG_FUNCTIONS - set(found)
    assert not fixed, f"no longer over {MAX_FUNCTION_LINES} lines, remove from KNOWN_LONG_FUNCTIONS: {sorted(fixed)}"


def test_function_lengths_count_methods_and_nested_functions(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("class A:\n    def f(self):\n        def g():\n            return 1\n        return g\n\n"
                   "@staticmethod\ndef h():\n    pass\n")
    assert function_lengths(src) == {"A.f": 4, "A.f.g": 2, "h": 2}


# --------------------------------------------------------------------------------------------------
# (b) import cycles
# --------------------------------------------------------------------------------------------------

#: the import cycles of ufm_coreg today (sets of modules); this set must only shrink
KNOWN_CYCLES: set[frozenset[str]] = set()


def module_names(root: Path) -> dict[str, Path]:
    mods = {}
    for p in python_files(root):
        rel = p.relative_to(root.parent).with_suffix("")
        mods[".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)] = p
    return mods


def _imported(module: str, is_pkg: bool, node: ast.AST, top: str, mods: dict) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == top]
    base = module.split(".")
    if not is_pkg:
        base = base[:-1]
    base = base[:len(base) - node.level + 1] if node.level else []
    target = ".".join(base + ([node.module] if node.module else []))
    if target.split(".")[0] != top:
        return []
    return [f"{target}.{a.name}" if f"{target}.{a.name}" in mods else target for a in node.names]


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the package modules it imports, from every import statement (lazy ones, inside
    functions or ``if TYPE_CHECKING``, included). An import of a name resolves to the deepest module
    that exists."""
    mods = module_names(root)
    graph = {}
    for name, p in mods.items():
        deps = set()
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for d in _imported(name, p.name == "__init__.py", node, root.name, mods):
                    while d not in mods and "." in d:
                        d = d.rsplit(".", 1)[0]
                    if d in mods and d != name:
                        deps.add(d)
        graph[name] = deps
    return graph


def import_cycles(graph: dict[str, set[str]]) -> set[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan). A submodule importing its
    own package's ``__init__`` is not an edge: Python runs the ``__init__`` first anyway."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: set[frozenset[str]] = set()

    def edges(v):
        return [w for w in graph[v] if not v.startswith(w + ".")]

    def connect(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges(v):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.add(frozenset(comp))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10000))
    try:
        for v in graph:
            if v not in index:
                connect(v)
    finally:
        sys.setrecursionlimit(limit)
    return out


def test_no_import_cycle_in_the_package():
    cycles = import_cycles(import_graph(PACKAGE))
    new = [sorted(c) for c in cycles - KNOWN_CYCLES]
    assert not new, f"import cycles (move the shared code to a module both import): {new}"
    fixed = [sorted(c) for c in KNOWN_CYCLES - cycles]
    assert not fixed, f"no longer a cycle, remove from KNOWN_CYCLES: {fixed}"


def test_the_import_graph_sees_lazy_and_relative_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from .. import c\n")  # sub -> c
    (pkg / "a.py").write_text("def f():\n    from .sub import b\n")  # a -> sub.b, inside a function
    (pkg / "sub" / "b.py").write_text("from pkg.a import f\nfrom . import helper\n")  # b -> a; helper: sub
    (pkg / "c.py").write_text("import pkg.sub.b\n")  # c -> sub.b
    g = import_graph(pkg)
    assert g["pkg.a"] == {"pkg.sub.b"} and g["pkg.sub.b"] == {"pkg.a", "pkg.sub"}
    assert g["pkg.sub"] == {"pkg.c"} and g["pkg.c"] == {"pkg.sub.b"}
    # b -> sub is a submodule importing its own package: not an edge, so sub and c are not in a cycle
    assert import_cycles(g) == {frozenset({"pkg.a", "pkg.sub.b"})}


# --------------------------------------------------------------------------------------------------
# (c) package size
# --------------------------------------------------------------------------------------------------

MAX_PACKAGE_MB = 15.0


def shipped_files(package: Path, pyproject: Path) -> list[Path]:
    """The files ``pip install`` puts in the package: its Python modules and the files matching
    ``[tool.setuptools.package-data]`` of ``pyproject``."""
    import tomllib

    conf = tomllib.loads(pyproject.read_text(encoding="utf-8"))
    patterns = conf.get("tool", {}).get("setuptools", {}).get("package-data", {}).get(package.name, [])
    out = []
    for p in package.rglob("*"):
        if not p.is_file() or "__pycache__" in p.parts:
            continue
        rel = p.relative_to(package).as_posix()
        # setuptools' globs do not cross a folder: "weights/*.pt" is not "weights/training/x.pt"
        if p.suffix == ".py" or any(fnmatch.fnmatch(rel, pat) and rel.count("/") == pat.count("/")
                                    for pat in patterns):
            out.append(p)
    return sorted(out)


def test_the_installed_package_is_at_most_15_mb():
    files = shipped_files(PACKAGE, ROOT / "pyproject.toml")
    assert any(p.name.endswith(".pt") for p in files)  # the shipped weights are counted
    mb = sum(p.stat().st_size for p in files) / 2 ** 20
    largest = sorted(files, key=lambda p: -p.stat().st_size)[:3]
    assert mb <= MAX_PACKAGE_MB, f"the package ships {mb:.1f} MB (> {MAX_PACKAGE_MB}); largest: {largest}"


def test_shipped_files_follow_the_package_data_globs(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "weights" / "training").mkdir(parents=True)
    (pkg / "__pycache__").mkdir()
    for rel in ("__init__.py", "weights/w.pt", "weights/notes.txt", "weights/training/ckpt.pt", "__pycache__/x.py"):
        (pkg / rel).write_bytes(b"x")
    pyproject = tmp_path / "pyproject.toml"
    pyproject.write_text('[tool.setuptools.package-data]\npkg = ["weights/*.pt"]\n')
    assert [p.relative_to(pkg).as_posix() for p in shipped_files(pkg, pyproject)] == ["__init__.py", "weights/w.pt"]


# --------------------------------------------------------------------------------------------------
# (d) no work-log narration in the docs and the package's docstrings
# --------------------------------------------------------------------------------------------------

#: label -> what a sentence about the history of the work (rather than the product) looks like
NARRATION = {
    "session": re.compile(r"\bsessions?\b", re.I),
    "issue number": re.compile(r"\bissues?\s*#?\d+|\bissue\s*#", re.I),
    "previously": re.compile(r"\bpreviously\b", re.I),
    "we tried": re.compile(r"\bwe\s+tried\b", re.I),
    "measured before": re.compile(r"\bwas\s+measured\s+before\b", re.I),
    # at the start of a line: "12: scale hypotheses ...", "## 3: ...", "- round 3: ..." (a one-digit
    # value without a heading or list mark, "0: none", is a parameter's documented value)
    "numbered entry": re.compile(r"(?m)^[ \t]*(?:[#>*-]+[ \t]*(?:(?:round|entry)[ \t]+)?\d{1,3}"
                                 r"|(?:(?:round|entry)[ \t]+)?\d{2,3})[ \t]*:[ \t]+[A-Za-z]", re.I),
    "machine path": re.compile(r"(?<![\w.~-])/(?:work|tmp)/"),
}

DOCS = ["README.md", "DESIGN.md", "docs/*.md"]

#: (file or file:qualified name, label) of today's narration; this set must only shrink
KNOWN_NARRATION: set = set()


def narration_in(text: str) -> set[str]:
    return {label for label, pattern in NARRATION.items() if pattern.search(text)}


def docstrings(path: Path) -> dict[str, str]:
    """Qualified name (``<module>`` for the module's) -> docstring, for ``path``."""
    out = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                doc = ast.get_docstring(child, clean=False)
                if doc:
                    out[prefix + child.name] = doc
                visit(child, prefix + child.name + ".")
            else:
                visit(child, prefix)

    tree = ast.parse(path.read_text(encoding="utf-8"))
    if ast.get_docstring(tree, clean=False):
        out["<module>"] = ast.get_docstring(tree, clean=False)
    visit(tree, "")
    return out


def narration() -> dict[tuple[str, str], str]:
    """(place, label) -> the first line that reads as a work log."""
    found = {}
    texts = []
    for pattern in DOCS:
        texts += [(p.relative_to(ROOT).as_posix(), p.read_text(encoding="utf-8")) for p in sorted(ROOT.glob(pattern))]
    for p in python_files(PACKAGE):
        texts += [(f"{p.relative_to(ROOT).as_posix()}:{name}", doc) for name, doc in docstrings(p).items()]
    for place, text in texts:
        for label, pattern in NARRATION.items():
            m = pattern.search(text)
            if m:
                start = text.rfind("\n", 0, m.start()) + 1
                end = text.find("\n", m.end())
                found[(place, label)] = text[start:len(text) if end < 0 else end].strip()[:160]
    return found


def test_docs_and_docstrings_describe_the_product_not_its_history():
    found = narration()
    new = {k: v for k, v in found.items() if k not in KNOWN_NARRATION}
    assert not new, f"work-log narration (history belongs in commit messages): {new}"
    fixed = KNOWN_NARRATION - set(found)
    assert not fixed, f"no longer narrates, remove from KNOWN_NARRATION: {sorted(fixed)}"


@pytest.mark.parametrize("text, label", [
    ("figures of session 12 (scale hypotheses)", "session"),
    ("as asked in issue #29", "issue number"),
    ("Masks and the quality verdict (issue 10)", "issue number"),
    ("the matcher previously ran at 224 px", "previously"),
    ("We tried a larger tile", "we tried"),
    ("0.8 px, as was measured before the change", "measured before"),
    ("Notes\n12: scale hypotheses, S1-S2 five seeds", "numbered entry"),
    ("## 17: a rechecked pair's candidate", "numbered entry"),
    ("- 3: the hypotheses' scope revisited", "numbered entry"),
    ("written to /work/main/runs/x.json", "machine path"),
    ("ufm-coreg demo /tmp/ufm-demo", "machine path"),
])
def test_each_narration_pattern_catches_its_example(text, label):
    assert narration_in(text) == {label}


def test_product_sentences_are_not_narration():
    text = ("The engine cuts the overlap into tiles of 512 px (step 1 of the pipeline).\n"
            "| s1-s2red | 0.819 | 12:30 UTC |\n"
            "Ratio 3:1 at 10 m; see docs/benchmarks.md and runs/stage1/; EPSG:4326.\n"
            "1. Install the plugin zip.\n"
            "max_shift: largest displacement searched (px);\n    0: none, the search is centred on zero.\n")
    assert narration_in(text) == set()
