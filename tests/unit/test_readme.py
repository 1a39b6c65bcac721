"""The README stays short and in step with the code: its first commands, its links, its picture.

Its other commands are checked with the site's (``tests/unit/test_docs.py``); the configuration
reference lives on the site (``docs/configuration.md``), generated from the schema.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()


def test_readme_starts_with_the_two_commands_and_ci_runs_the_second() -> None:
    assert README.index("```sh\n") < README.index("\n## ")  # the commands come first
    block = README.split("```sh\n", 1)[1].split("```", 1)[0].strip().splitlines()
    assert len(block) == 2
    assert "pip install" in block[0]
    assert "mavguide" in block[0].split("&&")[-1]
    assert "pytest" in block[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert block[1] in ci


def test_readme_is_short() -> None:
    assert len(README.splitlines()) <= 150


def test_readme_links_and_picture_exist() -> None:
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", README)
    assert "docs/images/flight.png" in targets
    missing = [t for t in targets if "://" not in t and not (ROOT / t).exists()]
    assert not missing, f"README links to missing files: {missing}"
    pages = ("docs/getting-started.md", "docs/real-vehicle.md", "docs/daemon.md", "docs/configuration.md")
    for page in pages:
        assert page in targets, f"README does not link {page}"
