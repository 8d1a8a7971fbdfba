"""What made a folder: ``riskmpc evaluate`` (a run folder) or ``riskmpc sweep`` (a sweep
folder), read off the files each one writes first. Each command refuses the other's
folder by name, so two kinds of results never mix in one folder, and ``riskmpc report``
refuses a folder that holds both."""

from __future__ import annotations

import os
from pathlib import Path

#: The files (or folders) that mark each kind.
MARKERS = {"run": ("config.json", "results.jsonl"), "sweep": ("sweep.json", "cells")}
_MADE_BY = {"run": "riskmpc evaluate", "sweep": "riskmpc sweep"}


class FolderKindError(ValueError):
    """A folder made by another command; the message names it and what to do."""


def folder_kinds(root: Path) -> list[str]:
    """The kinds whose marker files ``root`` holds (``[]``, ``["run"]``, ``["sweep"]``
    or, for a folder that mixes them, both)."""
    return [kind for kind, names in MARKERS.items()
            if any(os.path.lexists(Path(root) / name) for name in names)]


def _found(root: Path, kind: str) -> str:
    return ", ".join(n for n in MARKERS[kind] if os.path.lexists(Path(root) / n))


def refuse_other_kind(root: Path, kind: str) -> None:
    """Refuse (:class:`FolderKindError`) ``root`` for a writer of ``kind`` if it holds
    the other kind's files."""
    for other in folder_kinds(root):
        if other != kind:
            raise FolderKindError(
                f"{root} is a {other} folder made by `{_MADE_BY[other]}` (it holds "
                f"{_found(root, other)}); `{_MADE_BY[kind]}` does not write into it: choose "
                "another --out")


def check_single_kind(root: Path) -> None:
    """Refuse (:class:`FolderKindError`) a folder that holds both kinds' files."""
    if len(folder_kinds(root)) > 1:
        raise FolderKindError(f"{root} mixes a run folder ({_found(root, 'run')}) and a sweep "
                              f"folder ({_found(root, 'sweep')}); its results cannot be "
                              "reported: move one of them to a folder of its own")
