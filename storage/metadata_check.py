"""Which ``zarr.json`` of a store cannot be read: names the file behind an error deep in Zarr.

Zarr opens a hierarchy's nodes lazily, so a cut or foreign ``zarr.json`` of an inner group or
array surfaces as a bare ``JSONDecodeError`` (or ``KeyError``) from wherever it is first touched.
:func:`broken_metadata` walks the store's metadata documents and returns the first that is not
a JSON object, so an error can say ``FILE: what is wrong``.
"""

from __future__ import annotations

import json
import posixpath

import fsspec

__all__ = ["broken_metadata"]


def broken_metadata(url: str) -> tuple[str, str] | None:
    """The first metadata file of the store at ``url`` that does not parse, and why.

    Parameters
    ----------
    url : str
        A store path or fsspec URL.

    Returns
    -------
    (str, str) or None
        The file's path and the reason (one line), or None when every ``zarr.json`` parses (or
        the store cannot be listed: then the caller's own error stands).
    """
    try:
        fs, root = fsspec.core.url_to_fs(str(url))
        files = [str(root).rstrip("/") + "/zarr.json",
                 *sorted(str(p) for p in fs.glob(posixpath.join(str(root), "**", "zarr.json")))]
    except Exception:  # a listing that fails says nothing more than the error we explain
        return None
    for path in dict.fromkeys(files):
        where = path if "://" not in str(url) else fs.unstrip_protocol(path)
        try:
            with fs.open(path, "rb") as f:
                raw = f.read()
        except FileNotFoundError:
            return (where, "missing") if path == files[0] else None
        except OSError as exc:
            return where, f"cannot be read: {exc.strerror or exc}"
        try:
            doc = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            return where, f"not UTF-8 text (byte {exc.start})"
        except json.JSONDecodeError as exc:
            return where, f"not JSON ({exc.msg} at line {exc.lineno} column {exc.colno}: cut?)"
        if not isinstance(doc, dict) or doc.get("zarr_format") != 3:
            return where, "not a Zarr v3 metadata document"
    return None
