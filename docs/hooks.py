"""MkDocs hook: render the Sphinx roles of the code's docstrings as plain code.

The docstrings say ``:func:`wrap_angle` `` and ``:class:`~mavguide.link.companion.Companion` ``
(readable in an editor and in ``help()``); mkdocstrings renders the backticks as ``<code>`` and
would leave the role in front. This drops the role, and a leading ``~`` keeps only the last name,
as Sphinx does.
"""

from __future__ import annotations

import re
from typing import Any

_ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|attr|data|exc|obj|const):<code>(~)?([^<]*)</code>")


def _plain(m: re.Match[str]) -> str:
    name = m.group(2)
    if m.group(1):
        name = name.rsplit(".", 1)[-1]
    return f"<code>{name}</code>"


def on_page_content(html: str, **_: Any) -> str:
    """Every page's HTML, with the roles removed."""
    return _ROLE.sub(_plain, html)


# ---------------------------------------------------------------------------- the CLI reference

_CLI = re.compile(r"^<!-- cli-help: (.+?) -->$", re.MULTILINE)


def _help(command: str) -> str:
    """``COMMAND --help`` as the program prints it, run in this process (80 columns)."""
    import contextlib
    import io
    import os
    import shlex

    words = shlex.split(command)
    out = io.StringIO()
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "80"
    try:
        with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
            if words[0] == "mavguide":
                from mavguide.app.cli import main

                main([*words[1:], "--help"])
            elif words[0] == "mavguide-sim":
                from mavguide_sim.__main__ import main as sim_main

                sim_main([*words[1:], "--help"])
            else:
                raise ValueError(f"cli-help: unknown program {words[0]!r}")
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old
    text = out.getvalue().rstrip()
    if "usage:" not in text:
        raise ValueError(f"cli-help: `{command} --help` printed no usage")
    return text


def on_page_markdown(markdown: str, **_: Any) -> str:
    """``<!-- cli-help: mavguide scenario -->`` lines become that command's ``--help`` output."""
    return _CLI.sub(lambda m: "```text\n" + _help(m.group(1)) + "\n```", markdown)
