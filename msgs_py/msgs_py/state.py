"""Where nodes keep the state that must outlive them (pins, cut histories).

Both the sim (pins) and the builder (cut history, undo stack) default to the same
folder, ``$XDG_STATE_HOME/palpate`` (XDG base directories: the user's state, kept
across restarts, not configuration and not cache); each file in it is named after the
node that owns it, so several nodes share the folder without clashing.
"""

from __future__ import annotations

import os

__all__ = ["default_state_dir", "file_stem"]


def default_state_dir() -> str:
    """``$XDG_STATE_HOME/palpate``, or ``~/.local/state/palpate`` (XDG base directories)."""
    base = os.environ.get("XDG_STATE_HOME", "")
    if not os.path.isabs(base):  # the spec says: ignore a relative value
        base = os.path.join(os.path.expanduser("~"), ".local", "state")
    return os.path.join(base, "palpate")


def file_stem(node_name: str) -> str:
    """A file-name-safe form of a node's fully qualified name (``/ns/sim`` -> ``ns_sim``)."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in node_name.strip("/")) or "node"
