"""Every benchmark's --help opens with its docstring's whole first paragraph (a sentence cut at the
end of the docstring's first line told the reader half of what the script does)."""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
SCRIPTS = sorted(p for p in BENCH.glob("*.py") if "argparse" in p.read_text())


def _words(text: str) -> str:
    return "".join(text.split())         # argparse re-wraps, and breaks at hyphens


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_help_carries_the_docstring_s_first_paragraph(script):
    first = ast.get_docstring(ast.parse(script.read_text())).split("\n\n")[0]
    out = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert _words(first) in _words(out.stdout), f"--help of {script.name} lacks: {first!r}"
