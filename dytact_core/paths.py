"""Names that become paths, and outputs that are written whole or not at all.

Files DyTact reads (captures, bags, checkpoints) may come from anywhere, so
a name read from one (a camera name, an attachment name) is checked before
it is joined to a folder: it can only name something inside that folder.

Outputs (bags, capture folders, fit folders, exports) are never replaced
unless asked, and then atomically: :func:`atomic_output` has the writer fill
a temporary sibling, which is renamed into place only once it is complete.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Sequence

from dytact_core.errors import ConfigError, DytactError


def check_component(name: object, where: str, field: str, error: type[DytactError]) -> str:
    """Return `name` if it is one plain path component, else raise `error`.

    Plain: a non-empty string without ``/``, ``\\`` or NUL that is not
    ``.`` or ``..``; so it names an entry of the folder it is joined to and
    nothing else, on every platform.

    Parameters
    ----------
    name : the value read from the file
    where : the file (or topic) it was read from, for the message
    field : the field holding it, for the message
    error : the DytactError subclass to raise
    """
    if (not isinstance(name, str) or name in ("", ".", "..")
            or any(c in name for c in ("/", "\\", "\0"))):
        raise error(f"{where}: field {field!r} is {name!r}, expected a plain name "
                    "(no '/', '\\', '..' or empty name), since it becomes a file name")
    return name


def check_relative(name: object, where: str, field: str, error: type[DytactError]) -> str:
    """Return `name` if it is a relative path of plain components joined by ``/``.

    Every component must pass :func:`check_component`, so the path stays
    inside the folder it is joined to (no ``..``, no absolute path, no
    empty part, no backslash).
    """
    if not isinstance(name, str) or name.startswith("/"):
        raise error(f"{where}: field {field!r} is {name!r}, expected a relative path "
                    "inside the output folder")
    for part in name.split("/"):
        try:
            check_component(part, where, field, error)
        except DytactError:
            raise error(f"{where}: field {field!r} is {name!r}, expected a relative path of plain names "
                        f"(part {part!r} is not: no '\\', '..' or empty part)") from None
    return name


def refuse_existing(path: str | Path, overwrite: bool) -> None:
    """Raise :class:`ConfigError` if `path` exists and `overwrite` is false.

    An empty folder holds nothing to lose, so it does not count as existing.
    """
    path = Path(path)
    if overwrite or not (path.exists() or path.is_symlink()):
        return
    if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
        return
    raise ConfigError(f"{path}: output exists already, not overwriting (--overwrite replaces it)")


@contextmanager
def atomic_output(path: str | Path, overwrite: bool = False,
                  inputs: Sequence[str | Path] = ()) -> Iterator[Path]:
    """Write an output (file or folder) whole or not at all.

    Yields a path with the same name as `path` inside a fresh temporary
    sibling folder; the caller writes the complete output there. When the
    block ends without an error, that output takes the place of `path`;
    on any error (or an interrupt) it is removed and `path` is untouched.
    So `path` is always the old result, the new one, or (for a moment, when
    a folder replaces another) absent, never a mix of both.

    Parameters
    ----------
    path : the output
    overwrite : replace an existing output
    inputs : what the command reads; an output that is or holds one of them
        (or the working directory) is refused, since replacing it would
        delete the input

    Raises
    ------
    ConfigError
        `path` exists and `overwrite` is false (see :func:`refuse_existing`),
        it holds an input, or nothing can be written beside it; all before
        anything is written.
    """
    shown = Path(path)
    # abspath, not resolve: a symbolic link as the output is replaced itself.
    path = Path(os.path.abspath(shown))
    if path == Path(path.anchor):
        raise ConfigError(f"{shown}: not a file or folder that an output can replace")
    for held in (*inputs, Path.cwd()):
        if _inside(Path(held), path):
            raise ConfigError(f"{shown}: the output holds {held}, which replacing it would delete; "
                              "choose another output")
    refuse_existing(shown, overwrite)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    except OSError as exc:
        raise ConfigError(f"{shown}: cannot write the output there ({exc.strerror or exc})") from None
    try:
        new = staging / path.name
        yield new
        _swap_in(new, path, staging)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _inside(inner: Path, outer: Path) -> bool:
    """Whether `inner` is `outer` or lies under it (links followed)."""
    inner, outer = inner.resolve(), outer.resolve()
    return inner == outer or outer in inner.parents


def _swap_in(new: Path, path: Path, staging: Path) -> None:
    """Rename `new` onto `path`, moving an old folder (or a file a folder replaces) aside first."""
    if not (path.exists() or path.is_symlink()) or (new.is_file() and path.is_file()):
        os.replace(new, path)
        return
    # rename() cannot put a folder in the place of a non-empty folder or of a
    # file: move the old one into the staging folder (removed afterwards) first.
    old = staging / (path.name + ".old")
    os.replace(path, old)
    try:
        os.replace(new, path)
    except OSError:
        os.replace(old, path)
        raise


def read_json_object(path: Path, error: type[DytactError] = DytactError, missing: str = "file is missing") -> dict[str, Any]:
    """A file holding one JSON object; every problem raises `error` naming the file."""
    from dytact_core.jsonio import loads_json

    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {missing}")
    data = loads_json(path.read_bytes(), str(path), error)
    if not isinstance(data, dict):
        raise error(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data
