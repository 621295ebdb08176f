"""Static checks that catch what no test path happens to execute.

A NameError in a rarely-run CLI branch (``closed-loop``'s header line) once reached CI because no
unit test ran that branch; pyflakes' undefined-name rule (ruff F821) finds it in a second. The
project's ruff config ignores F821 because jaxtyping's dimension strings (``Float[Array, "N 3"]``)
look like undefined names to it, so this test runs F821 on its own and drops exactly those hits.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATHS = ["eco_jax", "tests", "bench"]


def _ruff() -> list[str]:
    exe = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    if not Path(exe).exists():
        pytest.fail("ruff is not installed: pip install -e '.[test]'")
    return [exe]


def _is_jaxtyping_dimension(hit: dict) -> bool:
    """True when the undefined name sits inside a jaxtyping shape string on its line."""
    path = Path(hit["filename"])
    line = path.read_text().splitlines()[hit["location"]["row"] - 1]
    col = hit["location"]["column"] - 1
    before = line[:col]
    return "Array, " in before and before.count('"') % 2 == 1


def test_no_undefined_names():
    out = subprocess.run(
        _ruff() + ["check", "--select", "F821", "--output-format", "json", "--exit-zero", *PATHS],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    hits = [h for h in json.loads(out.stdout) if not _is_jaxtyping_dimension(h)]
    found = [f"{h['filename']}:{h['location']['row']}: {h['message']}" for h in hits]
    assert not found, "\n".join(found)


def test_jaxtyping_filter_keeps_real_undefined_names(tmp_path):
    """The filter above must not hide a real NameError (else the test could never fail)."""
    src = tmp_path / "probe.py"
    src.write_text(
        "from jaxtyping import Array, Float\n\n\n"
        'def f(x: Float[Array, "N"]) -> str:\n'
        '    return f"{names}"\n'
    )
    out = subprocess.run(
        _ruff()
        + ["check", "--isolated", "--select", "F821", "--output-format", "json"]
        + ["--exit-zero", str(src)],
        capture_output=True,
        text=True,
        check=True,
    )
    hits = json.loads(out.stdout)
    kept = [h["message"] for h in hits if not _is_jaxtyping_dimension(h)]
    dropped = [h["message"] for h in hits if _is_jaxtyping_dimension(h)]
    assert kept == ["Undefined name `names`"]
    assert dropped == ["Undefined name `N`"]


def test_ruff_config_and_format_pass():
    """The rules in pyproject's [tool.ruff] and `ruff format`: what a contributor runs."""
    for args in (["check", *PATHS], ["format", "--check", *PATHS]):
        out = subprocess.run(_ruff() + args, cwd=ROOT, capture_output=True, text=True)
        assert out.returncode == 0, f"ruff {' '.join(args)}:\n{out.stdout}{out.stderr}"
