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
