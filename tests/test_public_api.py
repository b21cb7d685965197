"""The public API of scenegraph and sparmodel (issue 14, section 3): each package's ``__all__``
resolves, lazily (``import scenegraph`` loads no numpy, pyarrow or torch), the names mypy sees
are the names served, and tools/ and the docs' Python examples import only public names."""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: the packages (and the one public subpackage) whose ``__all__`` is the public API
PUBLIC = ("scenegraph", "sparmodel", "sparmodel.bench")
OURS = ("scenegraph", "sparmodel")


def _fresh(code: str) -> str:
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return res.stdout.strip()


@pytest.mark.parametrize("package", PUBLIC)
def test_every_public_name_resolves_to_its_defining_module(package: str) -> None:
    pkg = importlib.import_module(package)
    assert pkg.__all__ == sorted(set(pkg.__all__), key=pkg.__all__.index), "duplicates"
    assert set(pkg.__all__) == set(pkg._EXPORTS)
    for name in pkg.__all__:
        value = getattr(pkg, name)
        assert value is getattr(importlib.import_module(pkg._EXPORTS[name]), name), name
    assert set(pkg.__all__) <= set(dir(pkg))
    with pytest.raises(AttributeError, match=f"module '{package}' has no attribute 'nope'"):
        _ = pkg.nope


@pytest.mark.parametrize("package", PUBLIC)
def test_type_checking_imports_match_the_served_names(package: str) -> None:
    """mypy reads the ``if TYPE_CHECKING:`` imports; they must name the same objects."""
    pkg = importlib.import_module(package)
    tree = ast.parse(Path(pkg.__file__).read_text())
    seen: dict[str, str] = {}
    for node in tree.body:
        if isinstance(node, ast.If) and ast.unparse(node.test) == "TYPE_CHECKING":
            for imp in node.body:
                assert isinstance(imp, ast.ImportFrom) and imp.module is not None
                seen |= {a.name: imp.module for a in imp.names}
    assert seen == pkg._EXPORTS


def test_import_loads_nothing_heavy_and_scenegraph_never_torch() -> None:
    heavy = ("numpy", "pyarrow", "torch", "scipy")
    code = (
        "import sys\nimport scenegraph, sparmodel, sparmodel.bench\n"
        f"print(sorted(m for m in {heavy!r} if m in sys.modules))\n"
        "for n in scenegraph.__all__: getattr(scenegraph, n)\n"
        "print('numpy' in sys.modules, 'torch' in sys.modules)"
    )
    assert _fresh(code).splitlines() == ["[]", "True False"]


def test_function_named_like_its_submodule_stays_the_function() -> None:
    # public name first, then the submodule; and the submodule first (fresh interpreters)
    code = (
        "import scenegraph\nf = scenegraph.collate\nimport scenegraph.collate\n"
        "print(scenegraph.collate is f, callable(f))"
    )
    assert _fresh(code) == "True True"
    code = "import scenegraph.collate\nimport scenegraph\nprint(type(scenegraph.collate).__name__)"
    assert _fresh(code) == "function"
    import sparmodel

    module = importlib.import_module("sparmodel.train")
    assert sparmodel.train is module.train and callable(module.train_step)


def _imports(tree: ast.AST) -> list[tuple[int, str, list[str]]]:
    """``(line, module, names)`` of every import of our packages (``import x.y``: names [])."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.split(".")[0] in OURS:
                out.append((node.lineno, node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names if a.name.split(".")[0] in OURS]
    return out


def _violations(where: str, tree: ast.AST) -> list[str]:
    bad = []
    for line, module, names in _imports(tree):
        if module not in PUBLIC:
            bad.append(f"{where}:{line}: imports {module} (not public; use {PUBLIC})")
            continue
        public = set(importlib.import_module(module).__all__)
        bad += [f"{where}:{line}: {module}.{n} is not in __all__" for n in names if n not in public]
    return bad


def _doc_blocks() -> list[tuple[str, str]]:
    """Python code blocks of docs/*.md (tagged python, or untagged ones that parse)."""
    blocks = []
    fence = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
    for md in sorted((ROOT / "docs").glob("*.md")):
        for m in fence.finditer(md.read_text()):
            lang, body = m.groups()
            line = md.read_text()[: m.start()].count("\n") + 1
            if lang in ("python", "py", ""):
                blocks.append((f"{md.relative_to(ROOT)}:{line}", body))
    return blocks


def test_tools_import_only_public_names() -> None:
    tools = sorted((ROOT / "tools").glob("*.py"))
    assert len(tools) > 10
    bad = [
        v for f in tools for v in _violations(str(f.relative_to(ROOT)), ast.parse(f.read_text()))
    ]
    assert not bad, "\n".join(bad)


def test_python_in_tool_scripts_imports_only_public_names() -> None:
    heredoc = re.compile(r"<<'PYEOF'\n(.*?)^PYEOF$", re.S | re.M)
    blocks = [(f"tools/{sh.name}", m.group(1)) for sh in sorted((ROOT / "tools").glob("*.sh"))
              for m in heredoc.finditer(sh.read_text())]  # fmt: skip
    assert len(blocks) >= 4  # gpu_check.sh: data, syncs, onnx_check; bench_gpu.sh: profile
    bad = [v for where, body in blocks for v in _violations(where, ast.parse(body))]
    assert not bad, "\n".join(bad)


def test_doc_examples_import_only_public_names() -> None:
    checked, problems = 0, []
    for where, body in _doc_blocks():
        try:
            tree = ast.parse(body)
        except SyntaxError:
            continue  # an untagged block of shell or prose
        checked += bool(_imports(tree))
        problems += _violations(where, tree)
    assert not problems, "\n".join(problems)
    assert checked >= 2  # docs/metrics.md and docs/tools.md import sparmodel


def test_the_checker_catches_an_internal_import() -> None:
    tree = ast.parse(
        "from sparmodel.metrics import aggregate\nimport scenegraph.cache\n"
        "from sparmodel import aggregate, _EXPORTS\nfrom scenegraph import GraphConfig\n"
    )
    assert _violations("x.py", tree) == [
        "x.py:1: imports sparmodel.metrics (not public; use "
        "('scenegraph', 'sparmodel', 'sparmodel.bench'))",
        "x.py:2: imports scenegraph.cache (not public; use "
        "('scenegraph', 'sparmodel', 'sparmodel.bench'))",
        "x.py:3: sparmodel._EXPORTS is not in __all__",
    ]
