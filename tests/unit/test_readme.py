"""The README stays in step with the code: its first commands and its configuration reference."""

from __future__ import annotations

from pathlib import Path

from mavguide.config import describe

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()


def test_readme_starts_with_the_two_commands_and_ci_runs_the_second() -> None:
    block = README.split("```sh\n", 1)[1].split("```", 1)[0].strip().splitlines()
    assert len(block) == 2
    assert "pip install" in block[0]
    assert "mavguide" in block[0].split("&&")[-1]
    assert "pytest" in block[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert block[1] in ci


def test_every_config_key_is_documented_in_the_readme() -> None:
    missing = [key for key, *_ in describe() if f"`{key}`" not in README]
    assert not missing, f"README config reference lacks {missing}; regenerate with python -m mavguide.config"
