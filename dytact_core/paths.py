"""Names that become paths, and outputs that are written whole or not at all.

Files DyTact reads (captures, bags, checkpoints) may come from anywhere, so
a name read from one (a camera name, an attachment name) is checked before
it is joined to a folder: it can only name something inside that folder.
"""
from __future__ import annotations

from dytact_core.errors import DytactError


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
