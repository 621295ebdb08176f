"""The README's two set-up commands are the ones CI runs, and the pins name what they install."""

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _setup_lines() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)```", text, re.S)
    assert block, "README has no leading bash block"
    return [line.split("#")[0].strip() for line in block.group(1).strip().splitlines()]


def test_readme_starts_with_the_two_setup_commands():
    demo, tests = _setup_lines()
    assert demo.startswith("pip install -e . &&") and demo.endswith("eco-jax demo")
    assert tests.startswith('pip install -e ".[test') and "python -m pytest" in tests


def test_ci_runs_the_readme_test_command_verbatim_in_a_fresh_venv():
    ci = (ROOT / ".ci" / "run").read_text()
    test_cmd = _setup_lines()[1]
    ci_lines = [line.strip() for line in ci.splitlines()]
    assert test_cmd in ci_lines, f"{test_cmd!r} is not a line of .ci/run"
    # the venv is created before the command runs and activated for it
    venv_at = next(i for i, line in enumerate(ci_lines) if "-m venv" in line)
    activate_at = next(i for i, line in enumerate(ci_lines) if "bin/activate" in line)
    assert venv_at < activate_at < ci_lines.index(test_cmd)


def test_every_dependency_has_an_upper_bound():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(meta["dependencies"])
    for extra in meta["optional-dependencies"].values():
        reqs += extra
    for req in reqs:
        spec = re.split(r"[\[<>=!~;]", req, maxsplit=1)[0]
        bounded = "==" in req or "<" in req
        assert bounded, f"{spec}: no upper bound in {req!r} (pin what was tested)"
