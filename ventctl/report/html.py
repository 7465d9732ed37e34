"""Self-contained HTML reports: sections of text, tables and figures (PNG embedded as base64).

Library code: builds a string and writes it atomically; never prints.
"""

from __future__ import annotations

import base64
import html
import io
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
h1{font-size:1.6em;border-bottom:2px solid #357;padding-bottom:.2em}h2{font-size:1.25em;color:#357;margin-top:1.6em}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#eef2f7}td:first-child,th:first-child{text-align:left}
.pass{color:#1a7f37;font-weight:bold}.fail{color:#c62828;font-weight:bold}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}figcaption{font-size:.85em;color:#555}
p.note{font-size:.9em;color:#444}
.banner{font-size:1.3em;font-weight:bold;padding:.6em 1em;margin:1em 0;border-radius:4px;color:#fff}
.banner.pass{background:#1a7f37;color:#fff}.banner.fail{background:#c62828;color:#fff}
"""


def png_bytes(fig, dpi: int = 110) -> bytes:
    """A matplotlib figure as PNG bytes (the figure is closed afterwards)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


@dataclass
class Report:
    """An HTML report assembled section by section.

    Figures are kept as PNG bytes so they can be both embedded (base64) and written as files.
    """

    title: str
    parts: list = field(default_factory=list)
    figures: dict = field(default_factory=dict)  # file name -> PNG bytes

    def banner(self, text: str, passed: bool) -> None:
        """A coloured verdict banner (green PASS / red FAIL)."""
        self.parts.append(f'<div class="banner {"pass" if passed else "fail"}" id="verdict">{html.escape(text)}</div>')

    def heading(self, text: str) -> None:
        self.parts.append(f"<h2>{html.escape(text)}</h2>")

    def text(self, text: str, css: str = "") -> None:
        cls = f' class="{css}"' if css else ""
        self.parts.append(f"<p{cls}>{html.escape(text)}</p>")

    def table(self, header: list, rows: list, classes: list | None = None) -> None:
        """A table; ``classes[i][j]`` optionally sets a CSS class (e.g. 'pass'/'fail') on a cell."""
        th = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
        body = []
        for i, row in enumerate(rows):
            cells = []
            for j, v in enumerate(row):
                c = classes[i][j] if classes and classes[i] and classes[i][j] else ""
                cells.append(f'<td class="{c}">{html.escape(_fmt(v))}</td>' if c else f"<td>{html.escape(_fmt(v))}</td>")
            body.append("<tr>" + "".join(cells) + "</tr>")
        self.parts.append(f"<table><tr>{th}</tr>{''.join(body)}</table>")

    def figure(self, name: str, fig, caption: str = "") -> None:
        """Add a matplotlib figure (saved as ``name``, a .png file name) with a caption."""
        data = png_bytes(fig)
        self.figures[name] = data
        b64 = base64.b64encode(data).decode("ascii")
        cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
        self.parts.append(f'<figure><img alt="{html.escape(name)}" src="data:image/png;base64,{b64}">{cap}</figure>')

    def render(self) -> str:
        return ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
                f"<title>{html.escape(self.title)}</title><style>{_CSS}</style></head><body>"
                f"<h1>{html.escape(self.title)}</h1>{''.join(self.parts)}</body></html>\n")

    def write(self, directory: str | os.PathLike, name: str = "report.html") -> Path:
        """Write the HTML and every figure as PNG into ``directory`` (each file atomically)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        for fname, data in self.figures.items():
            write_atomic(d / fname, data)
        out = d / name
        write_atomic(out, self.render().encode("utf-8"))
        return out


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory and a rename, so a
    reader never sees a half-written file."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
