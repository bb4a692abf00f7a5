"""The tunnel CSV format: round trip, angle wrapping, every malformed file, and the train/test split."""

import hashlib

import numpy as np
import pytest

from flowdrone_app.sensing.calibration import (
    CSV_HEADER,
    CalibrationData,
    CalibrationError,
    read_calibration_csv,
    sha256_data,
    sha256_file,
    write_calibration_csv,
)

HEADER = ",".join(CSV_HEADER)
ROW = "2.5,90.0,1.9,2.0,2.1,1.8,1.85"


def _data(n=30, seed=0):
    g = np.random.default_rng(seed)
    volts = g.uniform(1.5, 2.5, (n, 5))
    return CalibrationData(g.uniform(1.3, 5.0, n), g.uniform(0, 360, n), volts, "test data")


def _write(tmp_path, text, name="t.csv"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_header_is_the_documented_one():
    assert HEADER == "speed_m_s,angle_deg,v1,v2,v3,v4,v5"


def test_round_trip(tmp_path):
    d = _data()
    p = write_calibration_csv(d, tmp_path / "sub" / "sweep.csv")
    assert p.read_text().splitlines()[0] == HEADER
    back = read_calibration_csv(p)
    assert len(back) == len(d) == 30
    assert np.allclose(back.speed_m_s, d.speed_m_s, atol=1e-6)
    assert np.allclose(back.angle_deg, d.angle_deg, atol=1e-6)
    assert np.allclose(back.volts, d.volts, atol=1e-7)
    assert back.source == str(p)
    # the card names the data by the file's sha256; in-memory data hash as the CSV they would write
    assert back.sha256 == sha256_file(p) == hashlib.sha256(p.read_bytes()).hexdigest()
    assert sha256_data(d) == sha256_file(p)
    assert sha256_data(back) == back.sha256


def test_arrays_are_read_only():
    d = _data()
    with pytest.raises(ValueError):
        d.volts[0, 0] = 1.0


@pytest.mark.parametrize(
    ("angle", "wrapped"),
    [(-10.0, 350.0), (360.0, 0.0), (725.0, 5.0), (359.5, 359.5), (-720.0, 0.0), (-1e-20, 0.0)],
)
def test_angles_wrap_to_0_360(tmp_path, angle, wrapped):
    p = _write(tmp_path, f"{HEADER}\n2.0,{angle!r},1.9,2.0,2.1,1.8,1.85\n")
    a = read_calibration_csv(p).angle_deg[0]
    assert 0.0 <= a < 360.0
    assert a == pytest.approx(wrapped, abs=1e-9)


def test_accepts_crlf_spaces_bom_and_blank_trailing_lines(tmp_path):
    text = "\ufeff" + " speed_m_s , angle_deg,v1,v2,v3,v4,v5\r\n 2.5 , 90 ,1.9,2.0,2.1,1.8,1.85\r\n\r\n\r\n"
    p = tmp_path / "crlf.csv"
    p.write_bytes(text.encode("utf-8"))
    d = read_calibration_csv(p)
    assert len(d) == 1 and d.speed_m_s[0] == 2.5 and d.angle_deg[0] == 90.0
    assert d.sha256 == hashlib.sha256(p.read_bytes()).hexdigest()  # of the bytes, CRLF and all


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("", "empty file"),
        ("\n\n  \n", "empty file"),
        (f"{HEADER}\n", "no data rows"),
        ("speed,angle,v1,v2,v3,v4,v5\n" + ROW + "\n", "t.csv:1: wrong header"),
        (ROW + "\n" + ROW + "\n", "t.csv:1: wrong header"),  # the header is missing
        ("speed_m_s,angle_deg,v1,v2,v3,v4\n", "expected exactly 'speed_m_s,angle_deg,v1,v2,v3,v4,v5'"),
        (f"{HEADER}\n{ROW}\n2.5,90.0,1.9,2.0,2.1,1.8\n", "t.csv:3: expected 7 columns"),
        (f"{HEADER}\n{ROW},2.0\n", "t.csv:2: expected 7 columns"),
        (f"{HEADER}\n{ROW}\n{ROW}\n2.5,ninety,1.9,2.0,2.1,1.8,1.85\n", "t.csv:4: column angle_deg: not a"),
        (f"{HEADER}\n2.5,90.0,1.9,,2.1,1.8,1.85\n", "t.csv:2: column v2: not a number"),
        (f"{HEADER}\n2.5,90.0,1.9,nan,2.1,1.8,1.85\n", "t.csv:2: column v2: non-finite"),
        (f"{HEADER}\ninf,90.0,1.9,2.0,2.1,1.8,1.85\n", "t.csv:2: column speed_m_s: non-finite"),
        (f"{HEADER}\n2.5,90.0,1.9,2.0,2.1,1.8,-inf\n", "t.csv:2: column v5: non-finite"),
        (f"{HEADER}\n{ROW}\n-0.5,90.0,1.9,2.0,2.1,1.8,1.85\n", "t.csv:3: column speed_m_s: must be >= 0"),
    ],
)
def test_bad_csv_names_file_line_and_problem(tmp_path, text, needle):
    p = _write(tmp_path, text)
    with pytest.raises(CalibrationError) as exc:
        read_calibration_csv(p)
    msg = str(exc.value)
    assert needle in msg
    assert str(p) in msg


def test_wrong_header_says_what_was_expected(tmp_path):
    p = _write(tmp_path, "speed,angle,v1,v2,v3,v4,v5\n" + ROW + "\n")
    with pytest.raises(CalibrationError, match="expected exactly 'speed_m_s,angle_deg,v1,v2,v3,v4,v5'"):
        read_calibration_csv(p)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(CalibrationError, match="no such file") as exc:
        read_calibration_csv(tmp_path / "nope.csv")
    assert "nope.csv" in str(exc.value)
    with pytest.raises(CalibrationError, match="is a directory"):
        read_calibration_csv(tmp_path)


def test_not_utf8(tmp_path):
    p = tmp_path / "bin.csv"
    p.write_bytes(b"\xff\xfe\x00\x01garbage")
    with pytest.raises(CalibrationError, match="cannot read calibration data"):
        read_calibration_csv(p)


def test_calibration_error_is_a_value_error():
    assert issubclass(CalibrationError, ValueError)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"volts": np.ones((3, 4))}, "shape"),
        ({"angle_deg": np.zeros(2)}, "same number of rows"),
        ({"speed_m_s": np.array([1.0, np.nan, 2.0])}, "non-finite"),
        ({"volts": np.full((3, 5), np.inf)}, "non-finite"),
        ({"speed_m_s": np.array([1.0, -2.0, 2.0])}, ">= 0"),
    ],
)
def test_data_object_validates(kwargs, needle):
    base = {"speed_m_s": np.ones(3), "angle_deg": np.zeros(3), "volts": np.ones((3, 5)), "source": "x"}
    with pytest.raises(CalibrationError, match=needle):
        CalibrationData(**{**base, **kwargs})


def test_split_is_seeded_disjoint_and_complete():
    d = _data(100)
    train, test = d.split(np.random.default_rng(3), 0.2)
    assert len(test) == 20 and len(train) == 80
    again_train, again_test = d.split(np.random.default_rng(3), 0.2)
    assert np.array_equal(test.volts, again_test.volts) and np.array_equal(train.volts, again_train.volts)
    other, _ = d.split(np.random.default_rng(4), 0.2)
    assert not np.array_equal(other.volts, train.volts)
    rows = {tuple(r) for r in d.volts}
    assert {tuple(r) for r in train.volts} | {tuple(r) for r in test.volts} == rows
    assert not {tuple(r) for r in train.volts} & {tuple(r) for r in test.volts}
    assert "train" in train.source and "test" in test.source


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.1, 1.5])
def test_split_rejects_bad_fractions(fraction):
    with pytest.raises(CalibrationError, match="test_fraction"):
        _data(10).split(np.random.default_rng(0), fraction)


def test_split_needs_two_rows():
    with pytest.raises(CalibrationError, match="cannot be split"):
        _data(1).split(np.random.default_rng(0), 0.5)
