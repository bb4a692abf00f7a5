"""The flight log's rows as CSV bytes: every value as ``"%.7g"``, comma-separated, one line per row.

``format_rows`` runs the C formatter (``flowdrone_app/runtime/_log_format.c``, built by ``setup.py``
where a compiler exists) and otherwise Python's own ``%`` formatting, :func:`python_format_rows`, which
stays the reference: the two give the same bytes (tests/test_log_format.py holds them equal over
millions of values, ties, boundaries and non-finite values included). Formatting the ~50 columns of
every tick is a tenth of a simulated flight's cost in Python, about a fortieth in C; on a real flight the
worker thread that writes the log holds the interpreter that much less.
"""

from __future__ import annotations

from collections.abc import Sequence

try:  # optional: depends on the build
    from flowdrone_app.runtime import _log_format as _c

    import_error = ""
except ImportError as exc:  # pragma: no cover - depends on the build
    _c = None
    import_error = str(exc)  # not built, or a broken file: what flowdrone check says


def available() -> bool:
    return _c is not None


def python_format_rows(rows: Sequence[Sequence[float]], n_columns: int) -> bytes:
    """The reference: Python's ``%`` formatting of each row."""
    fmt = ",".join(["%.7g"] * n_columns) + "\n"
    return "".join(fmt % tuple(row) for row in rows).encode()


def format_rows(rows: Sequence[Sequence[float]], n_columns: int) -> bytes:
    """``rows`` (each ``n_columns`` numbers) as CSV lines; a row of another length raises TypeError,
    a value that is not a real number TypeError, as ``%`` formatting does."""
    if _c is not None:
        return _c.format_rows(rows, n_columns)  # type: ignore[no-any-return]
    return python_format_rows(rows, n_columns)
