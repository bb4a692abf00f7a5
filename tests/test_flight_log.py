import json
import math

import pytest

from flowdrone_app.runtime.flight_log import COLUMN_NAMES, FlightLog, read_log


def test_log_roundtrip_sidecar_and_no_overwrite(tmp_path):
    log = FlightLog.create(tmp_path, "f", {"controller": "baseline"})
    row = [float(i) for i in range(len(COLUMN_NAMES))]
    row[5] = math.nan
    log.append(row)
    log.flush()  # on disk before close: a crash keeps it
    assert len((tmp_path / "f.csv").read_text().splitlines()) == 2
    log.append(row)
    log.close({"ok": True})
    cols = read_log(log.csv_path)
    assert list(cols) == COLUMN_NAMES and len(cols["t_s"]) == 2 and math.isnan(cols[COLUMN_NAMES[5]][0])
    meta = json.loads(log.sidecar_path.read_text())
    assert meta["controller"] == "baseline" and meta["result"] == {"ok": True}
    assert meta["columns"][0] == {"name": "t_s", "unit": "s"} and "numpy" in meta["versions"]
    again = FlightLog.create(tmp_path, "f", {})
    assert again.csv_path.name == "f-1.csv"
    again.close()
    assert len(cols["t_s"]) == 2 and (tmp_path / "f.csv").exists()


def test_bad_rows_and_bad_files(tmp_path):
    log = FlightLog.create(tmp_path, "g", {})
    with pytest.raises(ValueError, match="layout has"):
        log.append([1.0, 2.0])
    log.close()
    broken = tmp_path / "broken.csv"
    broken.write_text("t_s,x\n1,2\n3\n")
    with pytest.raises(ValueError, match=r"broken\.csv:3"):
        read_log(broken)
