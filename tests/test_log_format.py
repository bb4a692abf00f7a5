"""The flight log's C formatter writes exactly what Python's ``"%.7g"`` writes: over random doubles of
every magnitude, exact and near ties at the seventh digit, powers of ten and their neighbours, integers,
numpy scalars and the non-finite values; and it refuses what ``%`` formatting refuses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flowdrone_app.runtime import log_format
from flowdrone_app.runtime.flight_log import COLUMN_NAMES

pytestmark = pytest.mark.skipif(not log_format.available(), reason="the C formatter is not built")


def _c():  # the extension itself (the module under test)
    from flowdrone_app.runtime import _log_format

    return _log_format


def _percent(x: object) -> str:
    return "%.7g" % x  # noqa: UP031 - what the log's formatting is held to


def _same(values: list[float]) -> None:
    """Every value formatted alone, and all of them as rows, exactly as Python formats them."""
    c = _c()
    wrong = [(x, c.format_value(x), _percent(x)) for x in values if c.format_value(x) != _percent(x)]
    assert not wrong, wrong[:5]
    n = 7
    rows = [values[i : i + n] for i in range(0, len(values) - len(values) % n, n)]
    assert log_format.format_rows(rows, n) == log_format.python_format_rows(rows, n)


def test_random_doubles_of_every_bit_pattern() -> None:
    rng = np.random.default_rng(0)
    _same(rng.integers(0, 2**63, 200_000, dtype=np.int64).view(np.float64).tolist())


def test_every_magnitude_both_signs() -> None:
    rng = np.random.default_rng(1)
    mags = rng.choice([-1.0, 1.0], 200_000) * 10.0 ** rng.uniform(-30, 30, 200_000)
    _same(mags.tolist())
    for scale in (1e-5, 1e-2, 1.0, 30.0, 1e4):  # what a flight log holds
        _same((rng.standard_normal(20_000) * scale).tolist())


def test_ties_and_near_ties_at_the_seventh_digit() -> None:
    rng = np.random.default_rng(2)
    values = []
    digits = rng.integers(1_000_000, 10_000_000, 20_000).tolist()
    exps = rng.integers(-12, 12, 20_000).tolist()
    for k, e in zip(digits, exps, strict=True):
        v = (k + 0.5) * 10.0 ** (e - 6)
        values += [v, math.nextafter(v, 0.0), math.nextafter(v, math.inf), -v]
    # exact binary ties (half to even): 1234567.5 -> 1234568, 1234566.5 -> 1234566
    values += [1234567.5, 1234566.5, 9999999.5, 1000000.5, 0.5, 2.5, 1.25e-7]
    _same(values)
    c = _c()
    assert not c.fast_way_decides(1234567.5) and not c.fast_way_decides(1234566.5)  # Python's way decides


def test_powers_of_ten_and_their_neighbours() -> None:
    values = []
    for e in range(-25, 26):
        for base in (1.0, 9.9999995, 9.999999, 9.99999949999, 9.99999950001, 1.0000005, 0.99999995):
            v = base * 10.0**e
            values += [v, math.nextafter(v, 0.0), math.nextafter(v, math.inf), -v]
    _same(values)


def test_decimals_integers_and_the_non_finite() -> None:
    values: list[float] = [k / 10**d for k in range(-300, 300) for d in range(8)]
    values += [float(k) for k in range(-20_000, 20_000, 7)]
    values += [0.0, -0.0, math.nan, -math.nan, math.inf, -math.inf, 5e-324, -5e-324, 2.2250738585072014e-308]
    values += [1.7976931348623157e308, -1.7976931348623157e308, 1e16, 123456789012.0]
    _same(values)
    # ints, bools and numpy scalars convert as "%g" converts them
    mixed = [True, False, 7, -(2**70), np.float64(0.1), np.int64(3), np.float32(0.1)]
    assert log_format.format_rows([mixed], len(mixed)) == log_format.python_format_rows([mixed], len(mixed))


def test_the_fast_way_formats_nearly_every_flight_value() -> None:
    rng = np.random.default_rng(3)
    c = _c()
    values = (rng.standard_normal(50_000) * 10.0 ** rng.uniform(-4, 4, 50_000)).tolist()
    assert sum(map(c.fast_way_decides, values)) >= 0.9999 * len(values)  # not all left to Python's way


def test_refuses_what_percent_formatting_refuses() -> None:
    n = len(COLUMN_NAMES)
    for rows in ([[1.0] * (n - 1)], [[1.0] * (n + 1)], [[1.0] * (n - 1) + ["x"]], [[1.0] * (n - 1) + [None]]):
        with pytest.raises(TypeError) as c_err:
            log_format.format_rows(rows, n)
        with pytest.raises(TypeError) as py_err:
            log_format.python_format_rows(rows, n)
        assert str(c_err.value) == str(py_err.value)
    with pytest.raises(ValueError, match="n_columns must be >= 1"):
        log_format.format_rows([[1.0]], 0)
    assert log_format.format_rows([], n) == b""


def test_a_flight_log_reads_back_what_was_written(tmp_path) -> None:
    """The log the C formatter writes parses back to the values at seven digits (read_log)."""
    from flowdrone_app.runtime.flight_log import FlightLog, read_log

    log = FlightLog.create(tmp_path, "f", {})
    rng = np.random.default_rng(4)
    rows = (rng.standard_normal((50, len(COLUMN_NAMES))) * 3.0).tolist()
    rows[3][5] = math.nan
    for row in rows:
        log.append(row)
    log.close()
    cols = read_log(log.csv_path)
    for j, name in enumerate(COLUMN_NAMES):
        expect = [float(_percent(r[j])) for r in rows]
        assert [v if not math.isnan(v) else "nan" for v in cols[name]] == [
            v if not math.isnan(v) else "nan" for v in expect
        ]
