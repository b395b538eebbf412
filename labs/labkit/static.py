"""An executed lab as one HTML page that works offline: `python -m labkit.static NOTEBOOK.ipynb`.

nbconvert's own HTML of an executed lab needs the network twice: the math is typeset in the
browser by MathJax from a CDN (offline it stays raw `$...$`), and a demo's output is drawn by
the ipywidgets renderer, also from a CDN, which wins over the demo's PNG picture stored next
to it (offline the demo is an empty box). This page has neither problem:

- math is converted to MathML while the page is written (latex2mathml); every current
  browser draws MathML itself, so no script is needed;
- an output that carries both a live widget and a static picture keeps the picture only
  (the page cannot run the kernel behind the widget anyway), and the widget state goes.

In the students' JupyterLab (`python -m labkit.jupyter`) File > Save and Export Notebook As >
HTML and `jupyter nbconvert --to html` do the same (the preprocessor is in their config).
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from nbconvert.preprocessors import Preprocessor

WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"
PICTURES = ("image/png", "image/jpeg", "image/svg+xml")
# A script URL that loads nothing: the template's MathJax tag stays, and never fetches.
NO_MATHJAX = "data:text/javascript,"
WIDGET_ONLY = "(an interactive control: open the notebook in JupyterLab and run it to use it)"
MAX_TEX = 5_000                       # a longer "formula" is left as it was written
# Characters Markdown would still act on inside the inline MathML (emphasis, escapes, links,
# code, math): written as character references, which mean the same in HTML.
_MARKDOWN_ACTIVE = str.maketrans({c: f"&#{ord(c)};" for c in "*_`\\[]$~"})
# latex2mathml leaves a few commands as their own text (`\arg`, `\{` after `\Big`)
_LEFTOVER = re.compile(r">\\([A-Za-z]+|[{}|])<")
_MATHML_NS = "http://www.w3.org/1998/Math/MathML"
_TAG = re.compile(r"</?([A-Za-z][\w-]*)([^<>]*)>")
_ATTRIBUTE = re.compile(r"([^\s=/]+)\s*=")
MATHML_TAGS = {"math", "mrow", "mi", "mn", "mo", "mtext", "mspace", "msub", "msup", "msubsup", "mfrac",
               "msqrt", "mroot", "mover", "munder", "munderover", "mstyle", "mtable", "mtr", "mtd",
               "mpadded", "mphantom", "menclose", "mfenced", "ms", "semantics", "annotation"}
MATHML_ATTRIBUTES = {"xmlns", "display", "mathvariant", "stretchy", "fence", "separator", "lspace",
                     "rspace", "minsize", "maxsize", "width", "height", "depth", "accent", "accentunder",
                     "linethickness", "columnalign", "rowspacing", "columnspacing", "displaystyle",
                     "scriptlevel", "movablelimits", "notation", "open", "close", "separators",
                     "mathcolor", "mathbackground", "mathsize", "largeop", "symmetric", "form"}


def math_spans(text: str) -> list[tuple[int, int, str, bool]]:
    """(start, end, tex, display) of every `$...$` and `$$...$$` outside code, in one pass.

    Code spans, fenced code and `\\$` are not math; an inline formula does not cross a blank
    line; a `$` with no partner is a dollar sign. Linear: each `find` starts past the last."""
    spans, i, n = [], 0, len(text)
    while i < n:
        ch = text[i]
        if ch == "\\":
            i += 2
        elif ch == "`":
            run = 1
            while i + run < n and text[i + run] == "`":
                run += 1
            close = text.find("`" * run, i + run)
            i = n if close < 0 else close + run
        elif ch == "$":
            double = text.startswith("$$", i)
            width = 2 if double else 1
            close = text.find("$$" if double else "$", i + width)
            if close < 0:
                i += width
                continue
            tex = text[i + width:close]
            if tex.strip() and (double or "\n\n" not in tex) and len(tex) <= MAX_TEX:
                spans.append((i, close + width, tex, double))
                i = close + width
            else:
                i += width
        else:
            i += 1
    return spans


def mathml(tex: str, display: bool) -> str | None:
    """The formula as one line of MathML that Markdown passes through, or None if it cannot."""
    from latex2mathml.converter import convert
    try:
        markup = convert(tex.strip(), display="block" if display else "inline")
    except Exception:                     # noqa: BLE001 - an odd formula stays as written
        return None
    # HTML needs no namespace for <math>, and with one nbconvert's heading pass (ElementTree)
    # writes `<ns0:math>`, which no browser draws
    markup = _LEFTOVER.sub(r">\1<", markup).replace("\n", " ").replace(f' xmlns="{_MATHML_NS}"', "")
    if not only_mathml(markup):
        return None
    return markup.translate(_MARKDOWN_ACTIVE)


def only_mathml(markup: str) -> bool:
    """True if every tag is a MathML element with presentation attributes only: latex2mathml
    copies `\\text{<script>}` and `\\href{...}` through, and a page must not run or link them."""
    for tag in _TAG.finditer(markup):
        name, attributes = tag.group(1), tag.group(2)
        if name not in MATHML_TAGS or any(a not in MATHML_ATTRIBUTES for a in _ATTRIBUTE.findall(attributes)):
            return False
    return "<" not in _TAG.sub("", markup)


def markdown_with_mathml(source: str) -> str:
    """A Markdown cell's source with each formula replaced by its MathML."""
    out, pos = [], 0
    for start, end, tex, display in math_spans(source):
        markup = mathml(tex, display)
        if markup is not None:
            out += [source[pos:start], markup]
            pos = end
    out.append(source[pos:])
    return "".join(out)


def keep_pictures(outputs: list) -> list:
    """Outputs with each live widget view replaced by the static picture beside it, or by a
    line saying what was there (a button or slider needs JupyterLab and a kernel)."""
    for output in outputs:
        data = output.get("data")
        if isinstance(data, dict) and WIDGET_VIEW in data:
            del data[WIDGET_VIEW]
            if not any(p in data for p in PICTURES):
                data.clear()
                data["text/plain"] = WIDGET_ONLY
    return outputs


class OfflinePage(Preprocessor):
    """nbconvert preprocessor: MathML for the math, pictures instead of widget views."""

    def preprocess(self, nb, resources):
        for cell in nb.cells:
            if cell.cell_type == "markdown":
                cell.source = markdown_with_mathml(cell.source)
            elif cell.cell_type == "code":
                keep_pictures(cell.get("outputs", []))
        nb.metadata.pop("widgets", None)      # no view is left: no renderer script from a CDN
        return nb, resources


def exporter_config() -> dict:
    """The nbconvert settings (Jupyter config) that make every HTML export an offline page."""
    return {"HTMLExporter": {"preprocessors": ["labkit.static.OfflinePage"], "mathjax_url": NO_MATHJAX}}


def to_html(notebook: Path) -> str:
    """The offline HTML page of one notebook file."""
    import nbformat
    from nbconvert import HTMLExporter
    from traitlets.config import Config

    exporter = HTMLExporter(config=Config(exporter_config()))
    body, _ = exporter.from_notebook_node(nbformat.read(notebook, as_version=4))
    return body


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m labkit.static", description=__doc__.splitlines()[0])
    parser.add_argument("notebooks", nargs="+", type=Path, help="executed .ipynb files")
    args = parser.parse_args(argv)
    for notebook in args.notebooks:
        if not notebook.is_file():
            print(f"{notebook}: no such notebook (give the path of an .ipynb file)", file=sys.stderr)
            return 2
        target = notebook.with_suffix(".html")
        target.write_text(to_html(notebook), encoding="utf-8")
        print(f"wrote {target} (opens offline: pictures and math included)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
