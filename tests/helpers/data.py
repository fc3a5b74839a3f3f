"""The recorded data (``shared/data``, not part of the repository), found once for every test.

It is looked for, in order: in ``$PROJKIN_SHARED_DATA``; in ``shared/data`` inside the repository
or beside it or beside any folder above it (a fresh clone in CI has ``shared/`` copied beside
it); and beside the main working tree when the repository is a git worktree elsewhere
(``git worktree add /tmp/x`` leaves ``shared/`` beside the main tree).

Tests that need it are marked ``@needs_recorded`` (the trials file) or ``@needs_aruco`` (the
ArUco image folder): both are the ``recorded`` marker, which tests/conftest.py turns into a skip
naming what is missing, and which ``pytest -m "not recorded"`` deselects.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from helpers import REPO

TRIALS_NAME = "rx90_sigma0.1.trials.json"
ARUCO_INDEX = "rx90_aruco/index.json"


def _main_worktree(repo: Path) -> Path | None:
    """The main working tree of the git repository ``repo`` is a linked worktree of, else None."""
    git = repo / ".git"
    if not git.is_file():  # a directory: repo is the main working tree itself
        return None
    try:
        gitdir = Path(git.read_text(encoding="utf-8").split("gitdir:", 1)[1].strip())
        gitdir = gitdir if gitdir.is_absolute() else (repo / gitdir)
        common = (gitdir / (gitdir / "commondir").read_text(encoding="utf-8").strip()).resolve()
    except (OSError, IndexError):
        return None
    return common.parent if common.name == ".git" else None


def candidates(repo: Path = REPO) -> list[Path]:
    """Folders that may hold the recorded data, in the order they are tried."""
    found = [Path(os.environ["PROJKIN_SHARED_DATA"])] if os.environ.get("PROJKIN_SHARED_DATA") else []
    roots = [repo, *repo.parents]
    main = _main_worktree(repo)
    if main is not None:
        roots += [main, *main.parents]
    found += [root / "shared" / "data" for root in roots]
    return list(dict.fromkeys(found))


def shared_data(repo: Path = REPO) -> Path:
    """The first candidate folder that holds the recorded trials or the ArUco folder (else the first
    folder beside the repository, which does not exist: tests that need it are skipped)."""
    for folder in candidates(repo):
        if (folder / TRIALS_NAME).is_file() or (folder / ARUCO_INDEX).is_file():
            return folder
    return repo.parent / "shared" / "data"


SHARED_DATA = shared_data()
RECORDED = SHARED_DATA / TRIALS_NAME
ARUCO = SHARED_DATA / "rx90_aruco"

# The marker's arguments are the files (relative to SHARED_DATA) the test needs.
needs_recorded = pytest.mark.recorded(TRIALS_NAME)
needs_aruco = pytest.mark.recorded(ARUCO_INDEX)


def missing(names) -> list[str]:
    """The names (relative to SHARED_DATA) that are not there."""
    return [name for name in names if not (SHARED_DATA / name).exists()]
