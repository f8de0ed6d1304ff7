"""Names that become paths, and outputs that are written whole or not at all.

Files DyTact reads (captures, bags, checkpoints) may come from anywhere, so
a name read from one (a camera name, an attachment name) is checked before
it is joined to a folder: it can only name something inside that folder.

Outputs (bags, capture folders, fit folders, exports) are never replaced
unless asked, and then atomically: :func:`atomic_output` has the writer fill
a temporary sibling, which is renamed into place only once it is complete,
by a rename that itself refuses an output another run put there meanwhile.
"""
from __future__ import annotations

import ctypes
import errno
import os
import shutil
import tempfile
from contextlib import contextmanager, suppress
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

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


def refuse_existing(path: str | Path, overwrite: bool, kind: str | None = None,
                    replaces: Callable[[Path], bool] | None = None, what: str = "") -> None:
    """Raise :class:`ConfigError` if `path` exists and may not be replaced.

    Without `overwrite` anything there is refused; an empty folder holds
    nothing to lose, so it does not count as existing. With `overwrite`,
    what is there must still be of the output's `kind` ("file" or "folder";
    None: either) and pass `replaces` (whether it is an earlier output of
    the same command, described by `what`): ``--overwrite`` replaces an
    earlier output, never a folder in place of a file, or anything else.
    A symbolic link is replaced itself, whatever it points at.
    """
    path = Path(path)
    if not _exists(path) or _empty_folder(path):
        return
    if not overwrite:
        raise ConfigError(f"{path}: output exists already, not overwriting (--overwrite replaces it)")
    if path.is_symlink():
        return
    found = "folder" if path.is_dir() else "file"
    if kind is not None and found != kind:
        raise ConfigError(f"{path}: is a {found}, and this output is a {kind}; --overwrite replaces only an "
                          "earlier output of the same command: remove it or choose another output")
    if replaces is not None and not replaces(path):
        raise ConfigError(f"{path}: is not {what or 'an earlier output of this command'}; --overwrite replaces "
                          "only an earlier output of the same command: remove it or choose another output")


@contextmanager
def atomic_output(path: str | Path, overwrite: bool = False, inputs: Sequence[str | Path] = (), *,
                  kind: str | None = None, replaces: Callable[[Path], bool] | None = None, what: str = "",
                  keep_on: tuple[type[BaseException], ...] = ()) -> Iterator[Path]:
    """Write an output (file or folder) whole or not at all, and never over another run's.

    Yields a path with the same name as `path` inside a fresh temporary
    sibling folder; the caller writes the complete output there. When the
    block ends without an error, that output takes the place of `path`;
    on any error (or an interrupt) it is removed and `path` is untouched.
    So `path` is always the old result or the new one, never a mix.

    The final rename is the check that counts: it refuses (without
    `overwrite`) an output that appeared at `path` while this one was being
    written, so of two runs writing one output exactly one wins and the
    other raises :class:`ConfigError` naming the path. With `overwrite`
    what is there is swapped for the new output in one step where the
    system can (Linux ``renameat2``), and checked again as at the start
    (:func:`refuse_existing`). A write that fails because the disk is full
    (or a file size limit is hit) raises ConfigError naming `path`.

    Parameters
    ----------
    path : the output
    overwrite : replace an existing output
    inputs : what the command reads; an output that is or holds one of them
        (or the working directory) is refused, since replacing it would
        delete the input
    kind, replaces, what : what ``--overwrite`` may replace (see :func:`refuse_existing`)
    keep_on : exceptions that still put what was written in place before
        they propagate (``replay`` keeps what it recorded on Ctrl-C)

    Raises
    ------
    ConfigError
        At the start: `path` exists and may not be replaced, it holds an
        input, or nothing can be written beside it. At the end: another
        output took `path` meanwhile, or the disk is full.
    """
    shown = Path(path)
    # abspath, not resolve: a symbolic link as the output is replaced itself.
    path = Path(os.path.abspath(shown))
    if path == Path(path.anchor):
        raise ConfigError(f"{shown}: not a file or folder that an output can replace")
    for held in (*inputs, Path.cwd()):
        if inside(held, path):
            raise ConfigError(f"{shown}: the output holds {held}, which replacing it would delete; "
                              "choose another output")
    refuse_existing(shown, overwrite, kind, replaces, what)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    except OSError as exc:
        raise ConfigError(f"{shown}: cannot write the output there ({exc.strerror or exc})") from None
    try:
        new = staging / path.name
        try:
            yield new
        except keep_on:
            if _exists(new):
                _swap_in(new, shown, overwrite, replaces, what)
            raise
        except OSError as exc:
            if exc.errno in _FULL:
                raise ConfigError(f"{shown}: cannot write the output ({os.strerror(exc.errno)}); "
                                  "nothing was written") from None
            raise
        if not _exists(new):
            raise ConfigError(f"{shown}: the command wrote no output")
        _swap_in(new, shown, overwrite, replaces, what)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


# Write errors that mean "no room": the disk or quota is full, or a file size limit (ulimit -f) is hit.
_FULL = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def _exists(path: Path) -> bool:
    return path.exists() or path.is_symlink()


def _empty_folder(path: Path) -> bool:
    try:
        return path.is_dir() and not path.is_symlink() and not any(path.iterdir())
    except OSError:
        return False


def inside(inner: str | Path, outer: str | Path) -> bool:
    """Whether `inner` is `outer` or lies under it (links followed)."""
    inner, outer = Path(inner).resolve(), Path(outer).resolve()
    return inner == outer or outer in inner.parents


def _swap_in(new: Path, shown: Path, overwrite: bool, replaces: Callable[[Path], bool] | None,
             what: str) -> None:
    """Put `new` in the place of `shown`: refuse what appeared there, or (overwrite) replace it in one step."""
    path = Path(os.path.abspath(shown))
    kind = "folder" if new.is_dir() else "file"
    old = new.with_name(new.name + ".old")
    if overwrite and _exists(path) and not _empty_folder(path):
        refuse_existing(shown, True, kind, replaces, what)  # what is there now, not what was at the start
        if _rename(new, path, _RENAME_EXCHANGE):
            return  # the old output is now at `new`, inside the staging folder, removed with it
        if kind == "file" and not path.is_dir():
            os.replace(new, path)  # a file over a file or a link: rename(2) replaces it in one step
            return
        # No exchange here: move the old output aside (into the staging folder), then rename.
        with suppress(FileNotFoundError):  # gone meanwhile: nothing to move
            os.replace(path, old)
    try:
        _rename_noreplace(new, path)
    except FileExistsError:
        raise ConfigError(f"{shown}: another output appeared there while this run was writing it (two runs "
                          "into one output?); not overwriting it, this run's output is discarded") from None
    except BaseException:
        if _exists(old):
            with suppress(OSError):
                _rename_noreplace(old, path)
        raise


def _rename_noreplace(new: Path, path: Path) -> None:
    """Rename `new` to `path`; FileExistsError if `path` exists (an empty folder is taken as free)."""
    for _ in range(2):
        try:
            if _rename(new, path, _RENAME_NOREPLACE):
                return
            _rename_fallback(new, path)
            return
        except FileExistsError:
            if not _empty_folder(path):
                raise
            with suppress(OSError):  # fails when something arrived in it meanwhile: then it is taken
                os.rmdir(path)
    raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(path))


def _rename_fallback(new: Path, path: Path) -> None:
    """Rename without replacing, where ``renameat2`` is missing: a hard link for a file, rename(2) for a folder."""
    if new.is_dir():
        # rename(2) fails on an existing file or non-empty folder (an empty one holds nothing to lose).
        try:
            os.rename(new, path)
        except OSError as exc:
            if exc.errno in (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR, errno.EISDIR):
                raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(path)) from None
            raise
        return
    try:
        os.link(new, path)  # fails with EEXIST on anything there, links included
    except FileExistsError:
        raise
    except OSError:
        # No hard links on this filesystem: claim the name with an exclusive create (EEXIST if taken),
        # then replace the claim.
        os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
        os.replace(new, path)
    else:
        os.unlink(new)


_AT_FDCWD = -100
_RENAME_NOREPLACE, _RENAME_EXCHANGE = 1, 2


@lru_cache(maxsize=1)
def _renameat2() -> Callable[..., int] | None:
    """libc's renameat2 (Linux, glibc >= 2.28), or None."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


def _rename(src: Path, dst: Path, flags: int) -> bool:
    """renameat2(src, dst, flags): True when done, False when this system or filesystem lacks it.

    Raises FileExistsError (RENAME_NOREPLACE and `dst` exists) or the
    OSError of any other failure (RENAME_EXCHANGE and `dst` vanished: False)."""
    fn = _renameat2()
    if fn is None:
        return False
    if fn(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), flags) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP) or (flags == _RENAME_EXCHANGE and err == errno.ENOENT):
        return False
    raise OSError(err, os.strerror(err), str(dst))  # EEXIST makes it a FileExistsError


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
