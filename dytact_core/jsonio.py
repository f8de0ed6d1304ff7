"""JSON text from outside (a file, a bag's metadata, a message): parsed with one helper.

``json.loads`` fails in more ways than ``JSONDecodeError``: bytes that are
not UTF-8 raise ``UnicodeDecodeError``, and text nested deeper than the
interpreter's recursion limit (``[`` x 100000 then ``]`` x 100000, 200 KB)
raises ``RecursionError``. Every reader of such text goes through
:func:`loads_json`, so each of these becomes the reader's own
:class:`~dytact_core.errors.DytactError` naming where the text came from.
"""
from __future__ import annotations

import json
from typing import Any

from dytact_core.errors import DytactError


def loads_json(text: str | bytes, where: str, error: type[DytactError] = DytactError, hint: str = "") -> Any:
    """The value of the JSON `text` read from `where`.

    Parameters
    ----------
    text : the JSON text (bytes are decoded as json.loads does: UTF-8, -16 or -32)
    where : what the text came from (a file, a metadata field), for the message
    error : the DytactError subclass to raise
    hint : appended to the message (what the user can do about it)

    Raises
    ------
    `error` "<where>: not valid JSON (<reason>)<hint>" for malformed text,
    text that is not UTF-8, and text nested too deeply to parse.
    """
    try:
        return json.loads(text)
    except RecursionError:
        # The message of the RecursionError names the interpreter's limit, not the input.
        raise error(f"{where}: not valid JSON (nested too deeply to parse){hint}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{where}: not valid JSON ({exc}){hint}") from None
