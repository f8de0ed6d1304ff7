"""Importers: real multi-view hand-object datasets -> capture folders.

    from dytact_core.importers import ImportOptions, import_capture
    import_capture("dexycb", "DexYCB/20200709-subject-01/20200709_141754", "capture/",
                   ImportOptions(frames="0:30", mano_dir="mano/", scale=0.5))

Each format has a reader returning an :class:`Imported` (the capture and
the object's mesh and poses) and `dytact import FORMAT` on the command line.
Heavy modules load on first use, so `dytact --help` stays fast.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from dytact_core.errors import ConfigError

if TYPE_CHECKING:
    from dytact_core.importers.base import Imported, ImportOptions

FORMATS = ("dexycb", "hocap", "manus")
_LAZY = {"ImportOptions", "Imported", "load_object_track", "save_imported"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from dytact_core.importers import base

        return getattr(base, name)
    raise AttributeError(f"module 'dytact_core.importers' has no attribute {name!r}")


def read_source(fmt: str, src: str | Path, options: "ImportOptions | None" = None) -> "Imported":
    """Read a dataset sequence of format `fmt` (one of FORMATS) as an in-memory capture."""
    from dytact_core.importers.base import ImportOptions

    options = options or ImportOptions()
    if fmt == "dexycb":
        from dytact_core.importers.dexycb import read_dexycb

        return read_dexycb(src, options)
    if fmt == "hocap":
        from dytact_core.importers.hocap import read_hocap

        return read_hocap(src, options)
    if fmt == "manus":
        from dytact_core.importers.manus import read_manus

        return read_manus(src, options)
    raise ConfigError(f"import: format {fmt!r} is not one of {FORMATS}")


def import_capture(fmt: str, src: str | Path, out: str | Path, options: "ImportOptions | None" = None,
                   overwrite: bool = False) -> "Imported":
    """Read a dataset sequence and write it as a capture folder at `out` (whole or not at all)."""
    from dytact_core.importers.base import save_imported
    from dytact_core.paths import refuse_existing

    refuse_existing(out, overwrite)  # before reading, which takes a while
    imported = read_source(fmt, src, options)
    save_imported(imported, out, overwrite, inputs=[src])
    return imported


__all__ = ["FORMATS", "ImportOptions", "Imported", "import_capture", "load_object_track", "read_source",
           "save_imported"]
