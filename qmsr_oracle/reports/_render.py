"""Rendering helpers shared by the reports: number formats, Markdown and HTML tables, figures, files.

A leaf of the reports (it imports nothing of the package but the atomic
output helper): every report formats its numbers with :func:`fmt` and
:func:`pct`, draws with :func:`pyplot` (matplotlib's Agg backend, imported
on first use: matplotlib is for the commands that draw, never for
``--help``) and writes every file through :mod:`qmsr_oracle._util.atomic`
(:func:`write_text`, :func:`write_bytes`, :func:`write_report`): readers see
the old file or the new one, never half of one.
"""

from __future__ import annotations

import html
import io
import json
import math
import pathlib

from qmsr_oracle._util.atomic import atomic_output
from qmsr_oracle._util.jsonutil import clean_json

__all__ = ["METRIC_KEYS", "METRIC_HEAD", "fmt", "pct", "html_table", "md_table", "pyplot", "png_bytes",
           "write_text", "write_bytes", "write_report"]

#: The five metrics of Tables 1-4, in the paper's column order, and their column heads.
METRIC_KEYS = ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")
METRIC_HEAD = ("N@5", "N@10", "Top1", "R@1", "R@3")


def _missing(x) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))


def fmt(x, nd: int = 4) -> str:
    """A number with ``nd`` decimals; "—" for a missing one (None, or NaN before the JSON's null).

    >>> fmt(0.123456), fmt(2, 1), fmt(float("nan")), fmt(None)
    ('0.1235', '2.0', '—', '—')
    """
    return "—" if _missing(x) else f"{x:.{nd}f}"


def pct(x, nd: int = 1) -> str:
    """A share as a percentage with ``nd`` decimals; "—" for a missing one.

    >>> pct(0.98312), pct(0.98312, 2), pct(None)
    ('98.3%', '98.31%', '—')
    """
    return "—" if _missing(x) else f"{x * 100:.{nd}f}%"


def html_table(head, rows) -> str:
    """An HTML table: a head row, then per row a label (``<th>``) and its ready-made ``<td>`` cells."""
    out = ["<table>", "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for label, cells in rows:
        out.append(f"<tr><th>{html.escape(label)}</th>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def md_table(head, rows) -> str:
    """The Markdown twin of :func:`html_table` (each cell's text taken out of its ``<td>``)."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, cells in rows:
        vals = [c.split(">", 1)[1].rsplit("<", 1)[0] for c in cells]
        lines.append("| " + " | ".join([label] + vals) + " |")
    return "\n".join(lines)


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib  # start-up cost: only the commands that draw load matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def png_bytes(fig, *, dpi: int = 100) -> bytes:
    """``fig`` as PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def write_text(path, text: str) -> pathlib.Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_output(path) as tmp:
        tmp.write_text(text)
    return pathlib.Path(path)


def write_bytes(path, blob: bytes) -> pathlib.Path:
    """Write ``blob`` to ``path`` atomically."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(blob)
    return pathlib.Path(path)


def write_report(out_dir, stem: str, md: str, data: dict, png=None) -> dict:
    """Write ``STEM.md``, ``STEM.json`` and (a figure ``png``) ``STEM.png`` into ``out_dir``.

    The folder is created only now, after every computation. Returns the
    paths: ``markdown``, ``json`` (and ``png``).
    """
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out_dir / f"{stem}.md", "json": out_dir / f"{stem}.json"}
    write_text(paths["markdown"], md)
    write_text(paths["json"], json.dumps(clean_json(data), indent=2) + "\n")
    if png is not None:
        paths["png"] = out_dir / f"{stem}.png"
        with atomic_output(paths["png"]) as tmp:
            png.savefig(tmp, dpi=110, format="png")
    return paths
