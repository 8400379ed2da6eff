"""The experiment report: mean ± std and margins against hand-computed numbers."""

import math

from caml_seg.experiment import DISCUSSION_MARK, ROWS, summary, write_report


def fake_results():
    rows = {}
    for k, (row, *_rest) in enumerate(ROWS):
        # seed values 0.40+k/100 and 0.50+k/100 -> mean 0.45 + k/100, sample std 0.0707...
        rows[row] = [{"miou": 0.40 + k / 100, "iou": [0.2, math.nan]}, {"miou": 0.50 + k / 100, "iou": [0.4, math.nan]}]
    world = {"data": "d", "classes": ["floor", "sky"], "rows": rows, "curves": {}}
    return {"worlds": {"indoor": world}, "seeds": [0, 1], "settings": {"frames": 4}, "elapsed_s": 120.0}


def test_summary_mean_and_sample_std():
    s = summary(fake_results())
    m, sd = s["CAML"]["indoor"]
    k = [r[0] for r in ROWS].index("CAML")
    assert abs(m - (0.45 + k / 100)) < 1e-12
    assert abs(sd - math.sqrt(2 * 0.05**2)) < 1e-12  # stdev of two values 0.1 apart = 0.1/sqrt(2)


def test_report_table_margins_and_kept_discussion(tmp_path):
    path = tmp_path / "results.md"
    path.write_text("old\n" + DISCUSSION_MARK + "\n\n## Discussion\n\nmy analysis\n")
    write_report(fake_results(), path, "caml-seg experiment --seeds 0,1")
    text = path.read_text()
    names = [r[0] for r in ROWS]
    k_caml, k_aml, k_fcn = names.index("CAML"), names.index("AML (ground RGB-D → RGB)"), names.index("FCN (ground RGB)")
    assert f"| CAML | {100 * (0.45 + k_caml / 100):.1f} ± 7.1 | 60.1 / 66.8 |" in text
    assert f"| CAML − AML (ground RGB-D → RGB) | {k_caml - k_aml:+.1f} | +4.2 / +6.5 |" in text
    assert f"| CAML − FCN (ground RGB) | {k_caml - k_fcn:+.1f} | +8.9 / +10.6 |" in text
    assert "| sky |" not in text  # a class that never occurs (NaN everywhere) gets no row
    assert "| floor | 30.0 |" in text
    assert text.rstrip().endswith("my analysis") and "old" not in text.split(DISCUSSION_MARK)[0]
