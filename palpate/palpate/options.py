"""Command-line options shared by every ``palpate`` verb.

``--labels`` reads the same everywhere (``palpate build``, ``up``, ``demo``): ``1,2``, ``1 2``,
``1, 2`` and ``"1, 2"`` all mean labels 1 and 2.  The shell splits ``1, 2`` into ``1,`` and
``2``, so the option takes one or more words and parses them together.  Standard library only:
``palpate build`` and ``palpate info`` import it before anything heavy.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Iterable

__all__ = ["add_labels_option", "parse_labels"]

_SEPARATORS = re.compile(r"[,\s]+")


def parse_labels(words: str | Iterable[str]) -> list[int]:
    """Label values from command-line words: commas and/or spaces separate them.

    Parameters
    ----------
    words : str or iterable of str
        ``"1,2"``, ``["1", "2"]``, ``["1,", "2"]``, ``"1, 2"``, ...

    Returns
    -------
    list of int, in the order given (duplicates dropped)

    Raises
    ------
    ValueError
        no value at all, or a part that is not an integer.
    """
    text = words if isinstance(words, str) else " ".join(words)
    parts = [part for part in _SEPARATORS.split(text) if part]
    if not parts:
        raise ValueError(f"expected integers separated by commas or spaces (e.g. 1,2 or 1 2), got {text!r}")
    values: list[int] = []
    for part in parts:
        try:
            value = int(part)
        except ValueError:
            raise ValueError(f"expected integers separated by commas or spaces (e.g. 1,2 or 1 2), "
                             f"got {part!r} in {text!r}") from None
        if value not in values:
            values.append(value)
    return values


class _LabelsAction(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None) -> None:
        try:
            setattr(namespace, self.dest, parse_labels(values))
        except ValueError as error:
            raise argparse.ArgumentError(self, str(error)) from None


def add_labels_option(parser: argparse.ArgumentParser, *, help: str) -> argparse.Action:
    """Add ``--labels L [L ...]`` (``None`` when absent, else a list of int) to ``parser``."""
    return parser.add_argument("--labels", metavar="L", nargs="+", action=_LabelsAction, default=None,
                               help=f"{help}; e.g. 205, 1,2 or 1 2")
