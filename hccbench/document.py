"""Report documents: a list of blocks built from a template, rendered to Markdown or self-contained HTML.

A study's report is *a template plus the blocks its data gives*. A template (``hccbench/templates/*.md``) is
Markdown-like text in chunks separated by blank lines: ``#``/``##``/``###`` headings, paragraphs, ``- `` lists,
and placeholders. A chunk that is exactly ``${name}`` is replaced by the list of :class:`Block` given for
``name``; ``${name}`` inside text is replaced by a string (:class:`string.Template`, so a missing value is an
error, never a silent gap; ``$$`` is a literal ``$``). ``${contents}`` becomes the list of the document's
level-2 headings, linked (its own heading left out).

Rendering: :func:`render_markdown` (GitHub-flavoured tables) and :func:`render_html` (one file: CSS inline,
images embedded as base64 ``data:`` URIs so the page shows its plots wherever it is opened; a table with an
``id`` keeps it as its HTML id).
"""

from __future__ import annotations

import base64
import html
import mimetypes
import re
import string
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

CONTENTS = "contents"
CSS = (
    "body{font-family:system-ui,sans-serif;max-width:80em;margin:0 auto;padding:0 1em;font-size:15px;"
    "line-height:1.35}h1{font-size:1.45em;margin:.5em 0 .2em}h2{font-size:1.2em;margin-top:1.4em}"
    "h3{font-size:1.05em}table{border-collapse:collapse;margin:.4em 0}"
    "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right;vertical-align:top}"
    "td:first-child,th:first-child{text-align:left}th{background:#f3f3f3}img{max-width:100%}"
    "table#headline{font-size:.88em}table#headline td:nth-child(2){text-align:left;white-space:nowrap}"
    "p.note{color:#555;font-size:.92em}"
    "code{font-size:.92em}"
)


@dataclass
class Block:
    """One block of a document.

    Kinds: ``h`` (a = level, b = text), ``p`` (a = text), ``table`` (a = header, b = rows), ``img`` (a = path
    relative to the report's directory, b = alt text), ``ul`` (a = items), ``code`` (a = text), ``note``
    (a = text: a small-print paragraph). Text may hold inline Markdown: ``code``, ``**bold**``, links.

    Attributes:
        kind: The block kind.
        a: First payload (see kinds).
        b: Second payload.
        id: HTML id (tables: the browser test finds the headline by it).
    """

    kind: str
    a: Any = None
    b: Any = None
    id: str = ""


# ============================================================================================ templates
def load_template(name: str) -> str:
    """The text of ``hccbench/templates/<name>.md``."""
    return (resources.files("hccbench") / "templates" / f"{name}.md").read_text(encoding="utf-8")


def _chunk_blocks(chunk: str) -> list[Block]:
    m = re.match(r"^(#{1,6}) (.*)$", chunk)
    if m and "\n" not in chunk:
        return [Block("h", len(m.group(1)), m.group(2).strip())]
    lines = chunk.splitlines()
    if all(line.startswith("- ") for line in lines):
        return [Block("ul", [line[2:].strip() for line in lines])]
    if chunk.startswith("> "):
        return [Block("note", " ".join(line.removeprefix("> ").strip() for line in lines))]
    return [Block("p", " ".join(line.strip() for line in lines))]


def from_template(text: str, fields: Mapping[str, Any], blocks: Mapping[str, Sequence[Block]]) -> list[Block]:
    """The blocks of a template (see the module docstring for the syntax).

    Args:
        text: Template text.
        fields: Values of inline ``${name}`` placeholders (converted with ``str``).
        blocks: Block lists of the ``${name}`` chunks.

    Raises:
        KeyError: A placeholder without a value (a template bug).
    """
    out: list[Block] = []
    for chunk in re.split(r"\n\s*\n", text.strip()):
        chunk = chunk.strip()
        m = re.fullmatch(r"\$\{(\w+)\}", chunk)
        if m and m.group(1) == CONTENTS:
            out.append(Block(CONTENTS))
        elif m and m.group(1) in blocks:
            out.extend(blocks[m.group(1)])
        elif m:
            raise KeyError(f"template block '{m.group(1)}' has no value")
        else:
            out.extend(_chunk_blocks(string.Template(chunk).substitute({k: str(v) for k, v in fields.items()})))
    at = next((i for i, b in enumerate(out) if b.kind == CONTENTS), -1)
    heads = [b.b for i, b in enumerate(out) if b.kind == "h" and b.a == 2 and i != at - 1]
    return [Block("ul", [f"[{h}](#{slug(h)})" for h in heads]) if b.kind == CONTENTS else b for b in out]


def text_blocks(text: str) -> list[Block]:
    """Blocks of hand-written Markdown without placeholders (e.g. a report's ``notes.md``).

    The chunks of :func:`from_template` (``$`` is literal here), and lists whose items start with ``- `` or
    ``* `` and continue on indented lines.
    """
    out: list[Block] = []
    for chunk in re.split(r"\n\s*\n", text.strip()):
        lines = [line.rstrip() for line in chunk.strip("\n").splitlines()]
        if lines and lines[0].lstrip().startswith(("- ", "* ")):
            items: list[str] = []
            for line in lines:
                s = line.strip()
                if line.startswith(("- ", "* ")):
                    items.append(s[2:].strip())
                elif items:
                    items[-1] += " " + s
                else:
                    items.append(s)
            out.append(Block("ul", items))
        else:
            out.extend(_chunk_blocks("\n".join(line.strip() for line in lines)))
    return out


# ============================================================================================ rendering
def slug(text: str) -> str:
    """Anchor of a heading (GitHub's rule for plain text)."""
    s = re.sub(r"[^\w\- ]", "", text.lower()).strip()
    return re.sub(r"\s+", "-", s)


def _md_cell(x: Any) -> str:
    return str(x).replace("|", "\\|").replace("\n", " ")


def render_markdown(blocks: Sequence[Block]) -> str:
    """Markdown text of a document."""
    out: list[str] = []
    for bl in blocks:
        if bl.kind == "h":
            out.append("#" * bl.a + " " + bl.b)
        elif bl.kind == "p":
            out.append(bl.a)
        elif bl.kind == "note":
            out.append("> " + bl.a)
        elif bl.kind == "table":
            out.append("| " + " | ".join(_md_cell(h) for h in bl.a) + " |")
            out.append("|" + "|".join(":---" if i == 0 else "---:" for i in range(len(bl.a))) + "|")
            for r in bl.b:
                out.append("| " + " | ".join(_md_cell(x) for x in r) + " |")
        elif bl.kind == "img":
            out.append(f"![{bl.b}]({bl.a})")
        elif bl.kind == "ul":
            out.extend(f"- {x}" for x in bl.a)
        elif bl.kind == "code":
            out.append("```\n" + bl.a + "\n```")
        out.append("")
    return "\n".join(out)


def inline_html(text: str) -> str:
    """HTML of one line of inline Markdown (escaped; ``code``, ``**bold**``, ``[text](url)``)."""
    t = html.escape(str(text), quote=False)
    t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
    t = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", t)
    return re.sub(r"\[([^\]]+)\]\(([^)\s]+)\)", lambda m: f'<a href="{html.escape(m.group(2))}">{m.group(1)}</a>', t)


def keep_intervals(cell_html: str) -> str:
    """Non-breaking spaces inside ``value [lo, hi] unit`` so a table cell wraps between words, not numbers."""

    def glue(m: re.Match[str]) -> str:
        return m.group(0).replace(" ", "&nbsp;")

    out = re.sub(r"\S+ \[[^\]]*\](?: (?:%|[A-Za-zμ]{1,4}²?)(?![\w²]))?", glue, cell_html)
    return re.sub(r"(?:&lt;|&gt;|≤|≥) \S+ [\d.]+", glue, out)  # "≥ η 0.990" (escaped "<" is "&lt;")


def data_uri(path: Path) -> str:
    """``data:<mime>;base64,...`` of a file (images embedded in the HTML report)."""
    mime = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
    return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def render_html(blocks: Sequence[Block], title: str, base_dir: Path | None = None) -> str:
    """One self-contained HTML page of a document (the same content as the Markdown).

    Args:
        blocks: The document.
        title: Page title.
        base_dir: Directory the images' relative paths start from; they are embedded when the file exists
            there, else linked by their relative path.
    """
    out = [
        "<!DOCTYPE html>",
        "<html lang='en'><head><meta charset='utf-8'><meta name='viewport' content='width=device-width'>",
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>",
    ]
    for bl in blocks:
        if bl.kind == "h":
            out.append(f"<h{bl.a} id='{slug(bl.b)}'>{inline_html(bl.b)}</h{bl.a}>")
        elif bl.kind == "p":
            out.append(f"<p>{inline_html(bl.a)}</p>")
        elif bl.kind == "note":
            out.append(f"<p class='note'>{inline_html(bl.a)}</p>")
        elif bl.kind == "table":
            ident = f" id='{html.escape(bl.id)}'" if bl.id else ""
            out.append(f"<table{ident}><thead><tr>" + "".join(f"<th>{inline_html(h)}</th>" for h in bl.a))
            out.append("</tr></thead><tbody>")
            for r in bl.b:
                out.append("<tr>" + "".join(f"<td>{keep_intervals(inline_html(x))}</td>" for x in r) + "</tr>")
            out.append("</tbody></table>")
        elif bl.kind == "img":
            p = (base_dir / bl.a) if base_dir is not None else None
            src = data_uri(p) if p is not None and p.is_file() else html.escape(bl.a)
            out.append(f"<p><img src='{src}' alt='{html.escape(bl.b)}'></p>")
        elif bl.kind == "ul":
            out.append("<ul>" + "".join(f"<li>{inline_html(x)}</li>" for x in bl.a) + "</ul>")
        elif bl.kind == "code":
            out.append(f"<pre>{html.escape(bl.a)}</pre>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"
