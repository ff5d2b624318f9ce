"""A small HTML report writer: sections of text, tables and figures, in one folder a browser opens.

Figures are matplotlib figures saved as PNG next to ``index.html``; tables are lists of rows. No template
engine: the report is plain, readable HTML that survives being mailed around as a folder.
"""

from __future__ import annotations

import datetime as _dt
import html
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from labrig import __version__


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool | np.bool_)


def cell(v: Any) -> str:
    """A table cell as text: a float to 4 significant digits, a pair of numbers (an interval) to the digits its
    width supports (:mod:`labrig.numfmt`), None or NaN as "–", a flag as yes/no, anything else as its str."""
    from labrig.numfmt import format_interval, format_number

    if v is None:
        return "–"
    if isinstance(v, bool | np.bool_):
        return "yes" if v else "no"
    if isinstance(v, float | np.floating):
        return format_number(float(v), 4)
    if isinstance(v, list | tuple | np.ndarray) and len(v) == 2 and all(_is_number(x) for x in v):
        return format_interval(float(v[0]), float(v[1]))
    return str(v)


def _fmt(v: Any) -> str:
    return html.escape(cell(v))


class Report:
    """Collects sections and writes ``index.html`` (and figure PNGs) into ``folder``."""

    def __init__(self, folder: str | Path, title: str) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.title = title
        self.parts: list[str] = []
        self._n = 0

    def heading(self, text: str, level: int = 2) -> None:
        self.parts.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def text(self, text: str) -> None:
        self.parts.append(f"<p>{html.escape(text)}</p>")

    def pre(self, text: str) -> None:
        self.parts.append(f"<pre>{html.escape(text)}</pre>")

    def table(self, header: Sequence[str], rows: Sequence[Sequence[Any]], caption: str = "") -> None:
        head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{_fmt(v)}</td>" for v in row) + "</tr>" for row in rows)
        cap = f"<caption>{html.escape(caption)}</caption>" if caption else ""
        self.parts.append(f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")

    def figure(self, fig: Any, caption: str, name: str | None = None) -> Path:
        """Save a matplotlib figure as PNG in the folder and place it with its caption."""
        self._n += 1
        fname = f"{name or f'figure{self._n:02d}'}.png"
        path = self.folder / fname
        fig.savefig(path, dpi=110, bbox_inches="tight")
        import matplotlib.pyplot as plt

        plt.close(fig)
        self.parts.append(f'<figure><img src="{html.escape(fname)}" alt="{html.escape(caption)}">'
                          f"<figcaption>{html.escape(caption)}</figcaption></figure>")
        return path

    def write(self) -> Path:
        now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
        doc = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(self.title)}</title>
<style>
body {{ font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; font-size: 0.92em; }}
th, td {{ border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }}
th {{ background: #eee; }} caption {{ caption-side: bottom; font-size: 0.85em; color: #555; padding-top: 0.3em; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; }} figcaption {{ font-size: 0.9em; color: #444; }}
pre {{ background: #f6f6f6; padding: 0.8em; overflow-x: auto; }}
</style></head><body>
<h1>{html.escape(self.title)}</h1>
<p><small>labrig {html.escape(__version__)} · {now}</small></p>
{chr(10).join(self.parts)}
</body></html>
"""
        path = self.folder / "index.html"
        path.write_text(doc, encoding="utf-8")
        return path
