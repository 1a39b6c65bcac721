"""The documentation stays in step with the code.

- The site (``mkdocs.yml``, ``docs/``) builds with ``mkdocs build --strict``: a broken link, a
  missing anchor, a page outside the nav or an API object that no longer exists fails the suite.
- The configuration reference (``docs/configuration.md``) is the schema's generated table.
- Every command in a ``sh`` block of the README, the site and ``benchmarks/README.md`` is checked
  against the program it names: ``mavguide`` and ``mavguide-sim`` subcommands and the benchmark
  scripts are parsed by their own argparse parsers (execution stops right after a successful
  parse), configs named with ``--config`` are loaded, ``pip`` extras exist in ``pyproject.toml``,
  and third-party programs (MAVProxy, Dask) are asked for their ``--help``. Commands that are cheap
  are also run for real (``mavguide check``, ``python -m mavguide.config``, ``--help``).
  Usage synopses with placeholders belong in ``text`` blocks, which are not checked.
- User documentation names no issue numbers or commit hashes.
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from mavguide.config import describe, find_config, load

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
USER_DOCS = sorted([ROOT / "README.md", ROOT / "benchmarks" / "README.md", *DOCS.rglob("*.md")])
REGENERATE = "python docs/generate.py"


# ---------------------------------------------------------------------------- the site


def test_site_builds_strictly_with_no_warning(tmp_path: Path) -> None:
    for tool in ("mkdocs", "material", "mkdocstrings_handlers.python"):
        if importlib.util.find_spec(tool.split(".")[0]) is None:
            pytest.fail(f"{tool} is not installed in this environment: run "
                        "`.venv/bin/pip install -e '.[test]'` (the test extra includes the docs tools)")
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site),
                        "--config-file", str(ROOT / "mkdocs.yml")],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    assert "WARNING" not in out, out
    index = (site / "index.html").read_text()
    assert "images/flight.png" in index
    assert (site / "images" / "flight.png").is_file()
    # the API pages are rendered from the docstrings, not typed in
    link_api = (site / "api" / "link" / "index.html").read_text()
    assert "command_to_body_ned" in link_api
    assert "GuidanceLoop" in link_api
    control_api = (site / "api" / "control" / "index.html").read_text()
    assert "HorizonPolicy" in control_api
    assert "Guidance" in control_api
    # the command-line page is the programs' own --help, rendered at build time (docs/hooks.py)
    assert (site / "cli" / "index.html").read_text().count("usage:") >= 10
    # the benchmark notes page is benchmarks/README.md itself
    assert "sweep_bench" in (site / "benchmarks" / "index.html").read_text()


def test_configuration_page_is_the_schemas_generated_table() -> None:
    spec = importlib.util.spec_from_file_location("_mavguide_docs_generate", DOCS / "generate.py")
    assert spec is not None
    assert spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    text = (DOCS / "configuration.md").read_text()
    assert gen.config_page(text) == text, (
        "docs/configuration.md is out of step with mavguide/config.py: run "
        f"`{REGENERATE}` and commit docs/configuration.md")
    missing = [key for key, *_ in describe() if f"`{key}`" not in text]
    assert not missing, f"docs/configuration.md lacks {missing}; run `{REGENERATE}`"


def test_user_docs_name_no_issue_numbers_or_commit_hashes() -> None:
    issue = re.compile(r"\bissues? \d+\b", re.IGNORECASE)  # ours; upstream ones are cited as #N
    hashes = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
    found = []
    for path in USER_DOCS:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            for pat in (issue, hashes):
                for m in pat.finditer(line):
                    found.append(f"{path.relative_to(ROOT)}:{n}: {m.group(0)!r}")
    assert not found, "user documentation names issues or commits:\n" + "\n".join(found)


# ---------------------------------------------------------------------------- commands


@dataclass(frozen=True)
class Command:
    """One command of a ``sh`` block: where it is and its words."""

    where: str
    words: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.where}: {shlex.join(self.words)}"


def _sh_blocks(text: str) -> Iterator[tuple[int, str]]:
    """(first line number, body) of every ```sh block."""
    for m in re.finditer(r"^```sh\n(.*?)^```", text, re.MULTILINE | re.DOTALL):
        yield text.count("\n", 0, m.start()) + 2, m.group(1)


def doc_commands() -> list[Command]:
    """Every command of every ``sh`` block of the user documentation, ``&&`` chains split."""
    cmds: list[Command] = []
    for path in USER_DOCS:
        for first, body in _sh_blocks(path.read_text()):
            logical: list[tuple[int, str]] = []
            pending = ""
            for k, line in enumerate(body.splitlines()):
                if pending:
                    pending += " " + line.strip()
                else:
                    logical.append((first + k, ""))
                    pending = line.strip()
                if pending.endswith("\\"):
                    pending = pending[:-1]
                    continue
                logical[-1] = (logical[-1][0], pending)
                pending = ""
            for n, line in logical:
                words = shlex.split(line, comments=True)
                part: list[str] = []
                for w in [*words, "&&"]:
                    if w == "&&":
                        if part:
                            cmds.append(Command(f"{path.relative_to(ROOT)}:{n}", tuple(part)))
                        part = []
                    else:
                        part.append(w)
    return cmds


def inline_commands() -> list[Command]:
    """Concrete commands in inline code (`` `mavguide --udp 127.0.0.1:14540` ``): spans with an
    option. Those with a placeholder (FILE, DIR, HOST:PORT, N, …, [optional]) or a pipe are
    usage, not commands; those without an option name a subcommand."""
    cmds: list[Command] = []
    placeholder = re.compile(r"\b[A-Z][A-Z_:]*\b|…|\.\.\.|\[|\|")
    for path in USER_DOCS:
        text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.MULTILINE | re.DOTALL)
        for n, line in enumerate(text.splitlines(), 1):
            for m in re.finditer(r"`((?:mavguide|mavguide-sim) [^`]+)`", line):
                if not placeholder.search(m.group(1)) and " -" in m.group(1):  # a command, not a name
                    cmds.append(Command(f"{path.relative_to(ROOT)}:~{n}", tuple(shlex.split(m.group(1)))))
    return cmds


COMMANDS = doc_commands() + inline_commands()


def test_the_docs_have_commands_to_check() -> None:
    programs = {Path(c.words[0]).name for c in COMMANDS}
    assert {"mavguide", "mavguide-sim", "pip", "python"} <= programs, programs
    assert len(COMMANDS) >= 40


class _Parsed(Exception):
    """Raised right after a successful parse: the command is valid, nothing more runs."""

    def __init__(self, prog: str, ns: argparse.Namespace) -> None:
        super().__init__(prog)
        self.ns = ns


def _parse_only(monkeypatch: pytest.MonkeyPatch, entry: Callable[[list[str]], Any], args: list[str],
                cmd: Command) -> argparse.Namespace | None:
    """Run ``entry(args)`` until its parser has parsed ``args``; fail if the parse fails.

    Returns the namespace, or None for ``--help`` (which exits 0 inside the parser)."""
    original = argparse.ArgumentParser.parse_args

    def parse_args(self: argparse.ArgumentParser, args: Any = None, namespace: Any = None) -> Any:
        ns = original(self, args, namespace)
        raise _Parsed(self.prog, ns)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_args)
    try:
        rc = entry(args)
    except _Parsed as done:
        return done.ns
    except SystemExit as exc:
        if exc.code == 0 and ("--help" in args or "-h" in args):
            return None
        pytest.fail(f"{cmd}: the parser refused it (exit {exc.code})")
    finally:
        monkeypatch.undo()
    if rc == 0 and ("--help" in args or "-h" in args):
        return None
    pytest.fail(f"{cmd}: never reached its parser, or the parser refused it (returned {rc})")


def _written_configs() -> set[str]:
    """Config files the docs tell the reader to create (``--write-config FILE``)."""
    out: set[str] = set()
    for c in COMMANDS:
        for a, b in zip(c.words, c.words[1:], strict=False):
            if a == "--write-config":
                out.add(b)
    return out


def _check_config_value(value: str, cmd: Command) -> None:
    if value in _written_configs():
        return
    try:
        path = find_config(value)
    except Exception as exc:
        pytest.fail(f"{cmd}: --config {value} is neither a shipped config nor a file here: {exc}")
    load(path)  # a documented config must be valid


def _check_mavguide(monkeypatch: pytest.MonkeyPatch, cmd: Command, args: list[str]) -> None:
    from mavguide.app.cli import main

    ns = _parse_only(monkeypatch, main, args, cmd)
    if ns is None:
        return
    config = getattr(ns, "config", None)
    if isinstance(config, str | Path) and config is not None:
        _check_config_value(str(config), cmd)
    if args and args[0] == "scenario" and getattr(ns, "name", None):
        find_config(ns.name)


def _load_script(path: Path) -> Any:
    spec = importlib.util.spec_from_file_location(f"_docs_{path.stem}", path)
    assert spec is not None
    assert spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    saved = list(sys.path)
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.path[:] = saved
    return mod


def _help_text(*prog: str) -> str:
    exe = shutil.which(prog[0]) or str(Path(sys.executable).parent / prog[0])
    r = subprocess.run([exe, *prog[1:], "--help"], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert r.returncode == 0, f"{' '.join(prog)} --help failed: {r.stderr}"
    return r.stdout


def _check_flags_in_help(cmd: Command, words: list[str], help_text: str) -> None:
    for w in words:
        if w.startswith("--"):
            flag = w.split("=", 1)[0]
            assert flag in help_text, f"{cmd}: {flag} is not an option of {words[0]}"


def _extras() -> set[str]:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return set(data["project"]["optional-dependencies"])


def _check_pip(cmd: Command, args: list[str]) -> None:
    assert args[:1] == ["install"], f"{cmd}: only `pip install` is documented"
    for w in args[1:]:
        if w.startswith("-"):
            continue
        m = re.fullmatch(r"(\.|mavguide)(?:\[([a-z,]+)\])?", w)
        if m is None:
            assert w in {"mavproxy", "mavguide"}, f"{cmd}: installs {w!r}, which the project does not use"
            continue
        for extra in filter(None, (m.group(2) or "").split(",")):
            assert extra in _extras(), f"{cmd}: no extra [{extra}] in pyproject.toml"


@pytest.mark.parametrize("cmd", COMMANDS, ids=[str(c) for c in COMMANDS])
def test_every_documented_command_is_valid(cmd: Command, monkeypatch: pytest.MonkeyPatch) -> None:
    prog, args = Path(cmd.words[0]).name, list(cmd.words[1:])
    if prog == "mavguide":
        _check_mavguide(monkeypatch, cmd, args)
    elif prog == "mavguide-sim":
        from mavguide_sim.__main__ import main as sim_main

        ns = _parse_only(monkeypatch, sim_main, args, cmd)
        if ns is not None and ns.config:
            _check_config_value(ns.config, cmd)
    elif prog in ("python", "python3"):
        if args[:1] == ["-m"]:
            module, rest = args[1], args[2:]
            if module in ("venv", "pytest", "mkdocs"):
                return
            if module == "mavguide.config":
                r = subprocess.run([sys.executable, "-m", module, *rest], capture_output=True, text=True,
                                   cwd=ROOT, timeout=60)
                assert r.returncode == 0, f"{cmd}: {r.stderr}"
                assert "| key |" in r.stdout
                return
            mod = importlib.import_module(module)
            _parse_only(monkeypatch, mod.main, rest, cmd)
            return
        script = ROOT / args[0]
        assert script.is_file(), f"{cmd}: no such script"
        mod = _load_script(script)
        if inspect.signature(mod.main).parameters:
            _parse_only(monkeypatch, mod.main, args[1:], cmd)
        else:
            assert not args[1:], f"{cmd}: {script.name} takes no arguments"
    elif prog == "pip":
        _check_pip(cmd, args)
    elif prog == "mavproxy.py":
        _check_flags_in_help(cmd, [prog, *args], _help_text("mavproxy.py"))
    elif prog == "dask":
        _check_flags_in_help(cmd, [prog, *args[1:]], _help_text("dask", args[0]))
    elif prog == "bash":
        script = (ROOT / args[0]).resolve()
        if not str(script).startswith(str(ROOT)):
            return  # outside the repository (../shared): not ours to check
        assert script.is_file(), f"{cmd}: no such script"
    else:
        pytest.fail(f"{cmd}: unknown program {prog!r}; teach tests/unit/test_docs.py how to check it")


CHECKS = sorted({c.words[-1] for c in COMMANDS
                 if Path(c.words[0]).name == "mavguide" and c.words[1:2] == ("check",)
                 and c.words[-2] == "--config"})


@pytest.mark.parametrize("config", CHECKS)
def test_documented_checks_run(config: str, capsys: pytest.CaptureFixture[str]) -> None:
    from mavguide.app.cli import main

    if config in _written_configs():
        pytest.skip(f"{config} is the reader's own file")
    assert main(["check", "--config", config]) == 0
    assert "valid" in capsys.readouterr().out


@pytest.mark.parametrize("prog", ["mavguide", "mavguide-sim"])
def test_documented_help_runs(prog: str) -> None:
    text = _help_text(prog)
    assert "--udp" in text
    assert "--config" in text


def _modules_with_examples() -> list[str]:
    mods = []
    for folder, pkg in (("mavguide", "mavguide"), ("sim", "mavguide_sim")):
        for p in sorted((ROOT / folder).rglob("*.py")):
            if ">>> " in p.read_text():
                rel = p.relative_to(ROOT / folder).with_suffix("")
                mods.append(".".join([pkg, *rel.parts]).removesuffix(".__init__"))
    return mods


@pytest.mark.parametrize("module", _modules_with_examples())
def test_docstring_examples_run(module: str) -> None:
    """The Examples of the docstrings (rendered on the API pages) are doctests, and they pass."""
    import doctest

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0
    assert result.failed == 0, f"{module}: {result.failed} docstring example(s) fail"


SCENARIOS = sorted({c.words[2] for c in COMMANDS
                    if Path(c.words[0]).name == "mavguide" and c.words[1:2] == ("scenario",)
                    and len(c.words) > 2 and not c.words[2].startswith("-")})


@pytest.mark.parametrize("name", SCENARIOS)
def test_documented_scenarios_run(name: str, tmp_path: Path) -> None:
    """Each documented ``mavguide scenario NAME`` runs (shortened to 1 s, without plots)."""
    import json

    from mavguide.app.cli import main

    assert main(["scenario", name, "--out", str(tmp_path), "--duration", "1", "--no-plots"]) == 0
    runs = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert runs
    assert all(r["steps"] > 0 for r in runs)


@pytest.mark.parametrize("package", ["control", "link"])
def test_every_module_of_the_pure_core_has_an_api_section(package: str) -> None:
    page = (DOCS / "api" / f"{package}.md").read_text()
    mods = sorted(p.stem for p in (ROOT / "mavguide" / package).glob("*.py") if p.stem != "__init__")
    missing = [m for m in mods if f"::: mavguide.{package}.{m}\n" not in page]
    assert not missing, f"docs/api/{package}.md lacks {missing}: add a `::: mavguide.{package}.NAME` line"


FILE_SUFFIXES = {"csv", "toml", "json", "txt", "png", "tlog", "py", "md", "ulg", "parquet", "jsonl"}
NOT_KEYS = {"obstacles.requested", "obstacles.placed"}  # columns of a sweep's rows.csv


def test_every_config_key_the_docs_name_exists() -> None:
    """A key named in the docs (`` `controller.alpha1` ``, `` `[compensation]` ``) is in the schema:
    a renamed or removed key fails here until the docs follow."""
    import dataclasses

    from mavguide.config import REMOVED_KEYS, Config

    keys = {key for key, *_ in describe()}
    sections = {f.name for f in dataclasses.fields(Config)} | {k.split(".")[0] for k in REMOVED_KEYS}
    known = keys | {k.rsplit(".", i)[0] for k in keys for i in range(1, k.count(".") + 1)}
    known |= {k.replace("[]", "") for k in known}
    names = "|".join(sorted(sections))
    pattern = re.compile(r"`\[{0,2}((?:" + names + r")(?:\.[a-z_0-9]+)*)(?:\[\d*\])?\]{0,2}`")
    bad = []
    for path in USER_DOCS:
        if path.name == "configuration.md":
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            for m in pattern.finditer(line):
                name = m.group(1)
                if "." not in name and not m.group(0).startswith("`["):
                    continue  # a bare word such as `model` or `sim` in prose
                if name.rsplit(".", 1)[-1] in FILE_SUFFIXES or name in NOT_KEYS:
                    continue
                if name not in known or name in REMOVED_KEYS:
                    bad.append(f"{path.relative_to(ROOT)}:{n}: {m.group(0)}")
    assert not bad, "the docs name config keys the schema does not have:\n" + "\n".join(bad)


def test_every_subcommand_is_on_the_command_line_page() -> None:
    from mavguide.app.cli import SUBCOMMANDS

    page = (DOCS / "cli.md").read_text()
    missing = [c for c in SUBCOMMANDS if f"<!-- cli-help: mavguide {c} -->" not in page]
    assert not missing, f"docs/cli.md lacks {missing}: add a `<!-- cli-help: mavguide NAME -->` section"
