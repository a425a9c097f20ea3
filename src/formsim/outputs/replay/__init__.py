"""The interactive replay page of a run, and of a comparison: one self-contained HTML file.

:mod:`.embed` says what the page embeds and how a long run is thinned; :mod:`.page`
writes the file; ``viewer.js`` and ``viewer.css`` are the page's own code (no library).
"""

from .embed import RunView, frame_indices, payload, view_of_folder, view_of_result
from .page import (
    CSP,
    compare_html,
    iframe_html,
    replay_html,
    view_path,
    write_compare,
    write_replay,
)

__all__ = [
    "CSP",
    "RunView",
    "compare_html",
    "frame_indices",
    "iframe_html",
    "payload",
    "replay_html",
    "view_of_folder",
    "view_of_result",
    "view_path",
    "write_compare",
    "write_replay",
]
