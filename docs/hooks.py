"""mkdocs hook: links from a page to the repository outside docs/ (benchmarks/results/, recipes/, source
files) are checked against the checkout, so a broken one fails ``mkdocs build --strict`` as a broken page link
does, and shown as the repository path (the site only holds docs/)."""

from __future__ import annotations

import posixpath
import re
from pathlib import Path

from mkdocs.exceptions import PluginError

LINK = re.compile(r"\[([^\]]*)\]\((\.\./[^)#\s]+)(#[^)\s]*)?\)")


def on_page_markdown(markdown, page, config, files):
    docs = Path(config["docs_dir"]).resolve()
    root = docs.parent
    here = Path(page.file.abs_src_path).parent

    def outside(m: re.Match) -> str:
        text, target = m.group(1), m.group(2)
        path = (here / target).resolve()
        if docs in path.parents or path == docs:
            return m.group(0)  # inside docs/: mkdocs checks it
        if not path.exists():
            raise PluginError(f"{page.file.src_uri}: broken link to {target}")
        rel = posixpath.normpath(path.relative_to(root).as_posix())
        return f"{text} (`{rel}`)" if text and text.strip("`") != rel else f"`{rel}`"

    return LINK.sub(outside, markdown)
