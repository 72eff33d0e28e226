"""The live view's file follower against a DemoWriter writing in steps (independent: the rows written)."""

from __future__ import annotations

import math

import numpy as np

from study.console.tail import DemoTail
from study.data import JOINT_COLUMNS, DemoWriter


def test_tail_reads_complete_rows_as_they_arrive(tmp_path):
    path = tmp_path / "M1" / "demo-1.tsv"
    tail = DemoTail(path, window_s=1.0)
    assert tail.poll(now_s=0.0).n_rows == 0  # not created yet
    cols = ("t_s", "x_mm", "y_mm", "z_mm", "valid", "feasible", *JOINT_COLUMNS)
    rng = np.random.default_rng(3)
    rows = []
    with DemoWriter(path, cols, {"modality": "M1"}) as w:
        for i in range(30):
            valid = i % 5 != 4
            p = rng.normal(size=3) if valid else (math.nan,) * 3
            q = rng.uniform(-1, 1, 7)
            row = (i / 10, *p, valid, float(i % 2), *q)
            w.write_row(row)
            rows.append(row)
            if i == 9:
                s = tail.poll(now_s=0.5)
                assert s.n_rows == 10 and s.n_invalid == 2
        # a half-written line must wait for its end
        w._file.write("3.0\t1.0")
        w._file.flush()
        s = tail.poll(now_s=1.0)
        assert s.n_rows == 30 and s.n_invalid == 6
        np.testing.assert_allclose(s.joints_rad, rows[-1][6:], atol=1e-6)
        assert s.feasible == rows[-1][5]
        assert s.elapsed_s == 2.9
        # 30 rows arrived in the second since the first poll: 30 rows/s, 24 of them valid
        assert s.rate_hz == 30.0
        assert s.valid_fraction == 24 / 30
        w._file.write("\t2.0\t3.0\t1\t1\t" + "\t".join(["0.1"] * 7) + "\n")
    s = tail.poll(now_s=1.5)
    assert s.n_rows == 31
    pts = tail.points_mm
    assert pts.shape == (31, 3)
    np.testing.assert_allclose(pts[0], rows[0][1:4], atol=1e-6)
    assert np.all(np.isnan(pts[4])) and np.allclose(pts[-1], [1.0, 2.0, 3.0])
