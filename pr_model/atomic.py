"""Atomic output: a file or folder appears under its final name complete, or not at all.

Shared by ``pr_model`` and ``slam_pr`` (which depends on ``pr_model``), so both write the same way.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(final: str | Path, *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; move it onto ``final`` only if the block succeeds.

    With ``directory=True`` the temporary path is an (empty) folder, for outputs such as ROS 2
    bags. An existing ``final`` is replaced only after the new one is complete; on any error the
    temporary is removed and ``final`` is left as it was.
    """
    final = Path(final)
    if not directory and final.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a directory, not a file name", str(final))
    final.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{final.name}.tmp-"
    if directory:
        tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=final.parent))
    else:
        fd, name = tempfile.mkstemp(prefix=prefix, dir=final.parent)
        os.close(fd)
        tmp = Path(name)
    try:
        yield tmp
        if directory:
            os.chmod(tmp, 0o755)  # mkdtemp makes it private; outputs are for sharing
        if directory and final.exists():
            old = final.with_name(f".{final.name}.old-{os.getpid()}")
            os.replace(final, old)
            os.replace(tmp, final)
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old, ignore_errors=True)
            else:
                old.unlink(missing_ok=True)  # a file where the folder goes
        else:
            if not directory:
                os.chmod(tmp, 0o644)
            os.replace(tmp, final)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        raise


def replace_together(folder: str | Path, staged: dict[str, Path], replaces: Iterable[str] = ()) -> None:
    """Move each ``staged`` file or folder into ``folder`` under its name, as one set.

    What ``folder`` held under those names, and under ``replaces`` (earlier outputs this set
    makes stale), is moved aside first and removed once every new one is in. If a move fails or
    is interrupted, the new ones are taken out and the earlier ones put back, so ``folder`` never
    holds a mix of two sets. Staged paths must lie on ``folder``'s file system (a staging folder
    inside it), so that each move is a rename.
    """
    folder = Path(folder)
    aside = Path(tempfile.mkdtemp(prefix=".previous.tmp-", dir=folder))
    moved_aside: list[str] = []
    moved_in: list[str] = []
    try:
        for name in dict.fromkeys([*staged, *replaces]):
            if os.path.lexists(folder / name):
                os.replace(folder / name, aside / name)
                moved_aside.append(name)
        for name, path in staged.items():
            os.replace(path, folder / name)
            moved_in.append(name)
    except BaseException:
        for name in moved_in:
            _remove(folder / name)
        lost = []
        for name in moved_aside:
            try:
                os.replace(aside / name, folder / name)
            except OSError:
                lost.append(name)
        if lost:  # keep what could not be put back rather than removing it
            keep = folder / f"previous-{os.getpid()}"
            os.replace(aside, keep)
            raise OSError(f"{folder}: moving the new files in failed, and the earlier {', '.join(lost)} could not be "
                          f"put back; they are in {keep}")
        shutil.rmtree(aside, ignore_errors=True)
        raise
    shutil.rmtree(aside, ignore_errors=True)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def atomic_write_text(final: str | Path, text: str) -> None:
    """Write ``text`` to ``final`` atomically (UTF-8)."""
    with atomic_path(final) as tmp:
        tmp.write_text(text, encoding="utf-8")


def atomic_write_bytes(final: str | Path, data: bytes) -> None:
    """Write ``data`` to ``final`` atomically."""
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)


def _json_fallback(x):
    """numpy scalars and arrays as numbers and lists; anything else unknown (paths) as its str."""
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def atomic_write_json(final: str | Path, data, *, indent: int = 1) -> None:
    """``data`` as JSON (numpy values and paths included), written atomically."""
    import json

    atomic_write_text(final, json.dumps(data, indent=indent, default=_json_fallback) + "\n")
