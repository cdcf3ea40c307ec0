"""MkDocs hook: render the Sphinx markup that some docstrings use, for mkdocstrings' pages.

The docstrings are Google style, but several keep TorchRL's habit of Sphinx roles
(``:class:`~a.B```), inline ``:math:`...``` and ``.. math::`` blocks, which mkdocstrings
passes through as text. They become code spans and MathJax (``arithmatex``) math here.
"""

from __future__ import annotations

import re

_BLOCK_MATH = re.compile(r"<p>\.\. math::\s*(.*?)</p>", re.DOTALL)
_INLINE_MATH = re.compile(r":math:<code>(.*?)</code>", re.DOTALL)
_ROLE = re.compile(r":(?:class|meth|func|attr|mod|obj|data|exc):<code>(~?)([^<]*)</code>")


def _role(match: re.Match) -> str:
    short, target = match.groups()
    # "~a.b.C" shows as "C", as Sphinx does; "a.b.C" shows in full.
    return f"<code>{target.rsplit('.', 1)[-1] if short else target}</code>"


def on_page_content(html: str, **kwargs) -> str:
    html = _BLOCK_MATH.sub(lambda m: f'<div class="arithmatex">\\[{m.group(1)}\\]</div>', html)
    html = _INLINE_MATH.sub(lambda m: f'<span class="arithmatex">\\({m.group(1)}\\)</span>', html)
    return _ROLE.sub(_role, html)
