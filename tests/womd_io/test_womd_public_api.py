"""womd_io's public API: ``__all__`` resolves, codec internals stay out, and the tools and the
docs import womd_io only from its top level."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import womd_io

ROOT = Path(__file__).resolve().parents[2]
# ``from womd_io.x import ...`` / ``import womd_io.x`` at the start of a line (code, or code in
# a string such as a snippet run in a subprocess)
_SUBMODULE_IMPORT = re.compile(r"^\s*(?:from|import)\s+womd_io\.(\w+)", re.MULTILINE)
_FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.MULTILINE | re.DOTALL)
# the generated protobuf classes are the wire schema, public as a data format
_SCHEMA = {"proto"}
# benchmarks of the conversion's stages and writer settings time the internals, on purpose;
# bench_build_speed's child script runs against an older git ref (module paths)
_STAGE_BENCHMARKS = {
    "bench_convert.py": {"codec", "tables", "convert"},
    "bench_parquet_settings.py": {"codec", "tables", "convert", "tfrecord"},
    "bench_build_speed.py": {"convert"},
}


def test_every_public_name_resolves() -> None:
    assert womd_io.__all__ == sorted(set(womd_io.__all__))
    for name in womd_io.__all__:
        obj = getattr(womd_io, name)
        assert getattr(obj, "__module__", "").startswith("womd_io."), name
        assert name in dir(womd_io)
    for name in ("convert", "read_scenarios", "Scenario", "generate_scenario", "verify_dataset",
                 "ExitCode", "DecodeError", "source_fingerprint", "atomic_path"):  # fmt: skip
        assert name in womd_io.__all__
    assert callable(womd_io.convert)  # the function, not the submodule of the same name


@pytest.mark.parametrize(
    "internal",
    ["scenario_from_proto", "scenario_to_proto", "decode_scenario_generic",
     "decode_scenario_columns", "STATE_FIELDS", "fast_decode", "tracks_presence"],
)  # fmt: skip
def test_codec_internals_are_not_exported(internal: str) -> None:
    assert internal not in womd_io.__all__
    with pytest.raises(AttributeError, match=internal):
        getattr(womd_io, internal)


def test_public_import_stays_light() -> None:
    code = (
        "import sys, womd_io; from womd_io import ExitCode, UserError; "
        "print(sorted(m for m in ('numpy', 'pyarrow', 'google.protobuf') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def _submodule_imports(text: str) -> set[str]:
    return set(_SUBMODULE_IMPORT.findall(text))


def test_import_scanner_sees_submodule_imports() -> None:
    text = "from womd_io import convert\nx = '''\nfrom womd_io.codec import f\n'''\n import womd_io.wire\n"
    assert _submodule_imports(text) == {"codec", "wire"}
    doc = "prose `from womd_io.x import y`\n```python\nfrom womd_io.tables import t\n```\n"
    assert {m for block in _FENCE.findall(doc) for m in _submodule_imports(block)} == {"tables"}


def test_tools_import_womd_io_from_its_top_level() -> None:
    tools = sorted((ROOT / "tools").glob("*.py"))
    assert tools
    bad = {
        p.name: used
        for p in tools
        if (
            used := _submodule_imports(p.read_text())
            - _SCHEMA
            - _STAGE_BENCHMARKS.get(p.name, set())
        )
    }
    assert not bad, f"tools importing womd_io internals (use `from womd_io import ...`): {bad}"


def test_docs_code_blocks_import_womd_io_from_its_top_level() -> None:
    docs = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
    bad = {
        p.name: used
        for p in docs
        if p.exists()
        and (
            used := {m for b in _FENCE.findall(p.read_text()) for m in _submodule_imports(b)}
            - _SCHEMA
        )
    }
    assert not bad, f"docs code importing womd_io internals: {bad}"
