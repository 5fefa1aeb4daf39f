"""One report as Markdown (figures written beside it) and as self-contained HTML (figures embedded as base64).

A ``Page`` is a list of blocks, Markdown text or a PNG figure; both files are rendered from the
same blocks, so they say the same thing. Every file is written atomically.
"""

from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass, field
from pathlib import Path

from vloc_runtime.formats import atomic_write_bytes, atomic_write_text

FIGURES = "figures"
_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto; max-width: 1400px; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 3px 6px; vertical-align: top; }
th { background: #f2f2f2; }
tr:nth-child(even) td { background: #fafafa; }
code { background: #f4f4f4; padding: 0 3px; font-size: 0.9em; word-break: break-all; }
figure { display: inline-block; margin: 0.5em 1em 0.5em 0; vertical-align: top; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.8em; color: #555; max-width: 640px; }
h2 { border-bottom: 2px solid #ddd; padding-bottom: 0.2em; margin-top: 2em; }
"""


@dataclass(frozen=True)
class Figure:
    name: str  # file name under figures/, unique in the page
    png: bytes
    caption: str


@dataclass
class Page:
    title: str
    blocks: list[str | Figure] = field(default_factory=list)
    _names: set[str] = field(default_factory=set)

    def text(self, markdown: str) -> None:
        self.blocks.append(markdown.rstrip("\n") + "\n")

    def figure(self, name: str, png: bytes, caption: str) -> None:
        """Add a PNG; ``name`` is made file-safe and unique."""
        safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "figure"
        stem, candidate, number = safe.removesuffix(".png"), safe.removesuffix(".png") + ".png", 1
        while candidate in self._names:
            number += 1
            candidate = f"{stem}_{number}.png"
        self._names.add(candidate)
        self.blocks.append(Figure(candidate, png, caption))

    def markdown(self) -> str:
        parts = [f"# {self.title}\n"]
        for block in self.blocks:
            if isinstance(block, Figure):
                parts.append(f"![{_one_line(block.caption)}]({FIGURES}/{block.name})\n\n*{_one_line(block.caption)}*\n")
            else:
                parts.append(block)
        return "\n".join(parts)

    def html(self) -> str:
        import markdown as md  # installed with tensorboard, a declared dependency

        body = [f"<h1>{html.escape(self.title)}</h1>"]
        for block in self.blocks:
            if isinstance(block, Figure):
                data = base64.b64encode(block.png).decode("ascii")
                body.append(f'<figure><img alt="{html.escape(block.caption, quote=True)}" src="data:image/png;base64,{data}">'
                            f"<figcaption>{html.escape(block.caption)}</figcaption></figure>")  # fmt: skip
            else:
                body.append(md.markdown(_lists_apart(block), extensions=["tables", "fenced_code"]))
        return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                f"<title>{html.escape(self.title)}</title><style>{_STYLE}</style></head><body>\n"
                + "\n".join(body) + "\n</body></html>\n")  # fmt: skip

    def write(self, directory: Path, stem: str = "report") -> tuple[Path, Path]:
        """``<directory>/<stem>.md`` with ``figures/*.png`` beside it, and ``<stem>.html`` (self-contained)."""
        directory.mkdir(parents=True, exist_ok=True)
        for block in self.blocks:
            if isinstance(block, Figure):
                atomic_write_bytes(directory / FIGURES / block.name, block.png)
        markdown_path, html_path = directory / f"{stem}.md", directory / f"{stem}.html"
        atomic_write_text(markdown_path, self.markdown())
        atomic_write_text(html_path, self.html())
        # Figures of an earlier report into the same folder would sit beside this one's unreferenced.
        current = {block.name for block in self.blocks if isinstance(block, Figure)}
        for stale in (directory / FIGURES).glob("*.png"):
            if stale.name not in current:
                stale.unlink()
        return markdown_path, html_path


def _one_line(text: str) -> str:
    return " ".join(text.replace("[", "(").replace("]", ")").split())


def _lists_apart(markdown: str) -> str:
    """A blank line before a list that follows a paragraph line: python-markdown, unlike GitHub, needs one."""
    lines, previous = [], ""
    for line in markdown.splitlines():
        if line.startswith("- ") and previous.strip() and not previous.startswith(("- ", "  ")):
            lines.append("")
        lines.append(line)
        previous = line
    return "\n".join(lines) + "\n"


def demote_headings(markdown: str, levels: int = 3) -> str:
    """Headings of an included Markdown file pushed ``levels`` down, so they nest under the report's sections."""
    return re.sub(r"^(#{1,6}) ", lambda match: "#" * min(6, len(match.group(1)) + levels) + " ", markdown, flags=re.M)


def cell(text: object) -> str:
    """Text safe inside a Markdown table cell."""
    return str(text).replace("|", "\\|").replace("\n", " ")
