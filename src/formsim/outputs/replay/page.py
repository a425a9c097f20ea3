"""The replay page: one self-contained HTML file (no server, no CDN, no request).

The page is ``viewer.css`` and ``viewer.js`` (beside this module) inlined around the
JSON of one or more runs (:func:`formsim.outputs.replay.embed.payload`). Its
Content-Security-Policy (``default-src 'none'``) forbids the browser any request: the
page works from ``file://`` on a machine without a network, and the browser tests
check that none leaves it.
"""

from __future__ import annotations

import html
import json
from importlib import resources
from pathlib import Path

from ..atomic import atomic_write
from .embed import RunView, payload, view_of_folder, view_of_result

__all__ = [
    "replay_html",
    "compare_html",
    "write_replay",
    "write_compare",
    "view_path",
    "iframe_html",
    "CSP",
]

#: No request of any kind: scripts and styles are inline, images only ``data:``.
CSP = "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; img-src data:"


def _asset(name: str) -> str:
    return resources.files(__package__).joinpath(name).read_text(encoding="utf-8")


def _page(title: str, data: dict) -> str:
    # JSON inside <script>: "</" would close the element, so it is escaped.
    text = json.dumps(data, ensure_ascii=False, allow_nan=False, separators=(",", ":"))
    text = text.replace("</", "<\\/")
    return (
        '<!doctype html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f'<meta http-equiv="Content-Security-Policy" content="{CSP}">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f"<title>{html.escape(title)}</title>\n"
        f"<style>\n{_asset('viewer.css')}</style>\n</head>\n<body>\n"
        '<div id="app"><p>Loading the replay: it needs JavaScript.</p></div>\n'
        f'<script type="application/json" id="formsim-data">{text}</script>\n'
        f"<script>\n{_asset('viewer.js')}</script>\n</body>\n</html>\n"
    )


def _views(runs) -> list[RunView]:
    out = []
    for r in runs:
        out.append(r if isinstance(r, RunView) else view_of_result(r))
    return out


def replay_html(run) -> str:
    """The replay page of one run (a :class:`~formsim.Result` or a
    :class:`~formsim.outputs.replay.embed.RunView`), as a string."""
    (view,) = _views([run])
    return _page(f"formsim replay: {view.name}", {"title": view.name, "runs": [payload(view)]})


def compare_html(runs, labels=None, title: str = "comparison") -> str:
    """One page of several runs on one synced timeline, side by side or overlaid.

    Parameters
    ----------
    runs : sequence of Result or RunView
    labels : sequence of str, optional
        What each run is called on the page (a protocol's name); default the scenario's.
    """
    views = _views(runs)
    if labels is not None:
        from dataclasses import replace

        views = [replace(v, label=str(lab)) for v, lab in zip(views, labels, strict=True)]
    data = {"title": title, "runs": [payload(v, share=len(views)) for v in views]}
    return _page(f"formsim compare: {title}", data)


def write_replay(run, path: str | Path) -> Path:
    """Write the replay page of one run to ``path`` (atomically); returns the path."""
    p = Path(path)
    atomic_write(p, replay_html(run).encode("utf-8"))
    return p


def write_compare(runs, path: str | Path, labels=None, title: str = "comparison") -> Path:
    """Write :func:`compare_html` to ``path`` (atomically); returns the path."""
    p = Path(path)
    atomic_write(p, compare_html(runs, labels, title).encode("utf-8"))
    return p


def view_path(path: str | Path, out: str | Path | None = None) -> Path:
    """Build ``replay.html`` from an output folder of ``formsim run`` or its
    ``trajectory.npz``: into that folder unless ``out`` names the file."""
    view = view_of_folder(path)
    p = Path(path)
    folder = p if p.is_dir() else p.parent
    target = Path(out) if out is not None else folder / "replay.html"
    return write_replay(view, target)


def iframe_html(run, height: int = 640) -> str:
    """The replay page of ``run`` in an ``<iframe srcdoc>``, for Jupyter
    (``Result._repr_html_``): the page keeps its own scripts and styles."""
    doc = html.escape(replay_html(run), quote=True)
    return (
        f'<iframe srcdoc="{doc}" style="width:100%;height:{int(height)}px;border:1px solid #ddd" '
        'sandbox="allow-scripts" title="formsim replay"></iframe>'
    )
