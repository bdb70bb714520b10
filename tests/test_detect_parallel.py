"""Detection of many images in worker processes (harness.detect.batch, workers.py; issue 19): the
same tables as a serial run, bad images keep their reasons, a bad HHCAL_DETECT_JOBS is one error."""
from __future__ import annotations

import pytest

from harness import detect as D
from harness.detect import batch


def test_workers_give_the_serial_tables(shared, tmp_path):
    """Two real fisheye images and two unreadable files, blind, in 2 worker processes and serially:
    identical corners and per-image reports (same ids, positions, sigma_px, reasons, order)."""
    real = sorted((shared / "data" / "ocamcalib").glob("Fisheye2_*.jpg"))[:2]
    bad = [tmp_path / "broken.png", tmp_path / "empty.jpg"]
    bad[0].write_bytes(b"not an image")
    bad[1].write_bytes(b"")
    paths = [real[0], bad[0], real[1], bad[1]]
    serial = D.detect_images(paths, inner=(8, 6), square_mm=30.0, jobs=1)
    parallel = D.detect_images(paths, inner=(8, 6), square_mm=30.0, jobs=2)
    assert len(serial[0]) > 80                       # boards were found: the comparison is not empty
    assert serial[0].equals(parallel[0])
    assert serial[1].equals(parallel[1])
    assert list(parallel[1]["ok"]) == [True, False, True, False]
    assert parallel[1]["reason"].iloc[1] and parallel[1]["reason"].iloc[3]


@pytest.mark.parametrize("value", ["0", "two"])
def test_bad_job_count_is_a_detect_error(monkeypatch, value):
    monkeypatch.setenv("HHCAL_DETECT_JOBS", value)
    with pytest.raises(D.DetectError, match="HHCAL_DETECT_JOBS"):
        batch.default_jobs()
