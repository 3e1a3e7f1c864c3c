"""`probetool bench --quick` still runs every stage's benchmark (no time assertions)."""

from __future__ import annotations

import pytest


@pytest.mark.slow
def test_quick_benchmarks_run_and_write_a_report(run_cli, tmp_path):
    report = tmp_path / "BENCHMARKS.md"
    code, out, err = run_cli("-q", "bench", "--quick", "--out", tmp_path / "out", "--markdown", report)
    assert code == 0, err
    text = report.read_text()
    from probetool.bench import available_stages

    for stage in available_stages():
        assert (tmp_path / "out" / f"{stage}.md").exists()
    assert text.startswith("# probetool benchmarks") and "probetool bench" in text


def test_unknown_stage_is_a_usage_error(run_cli, tmp_path):
    code, _, err = run_cli("bench", "--only", "nope", "--out", tmp_path)
    assert code == 2 and "unknown benchmark stage" in err


def test_assemble_puts_saved_sections_together_without_running(run_cli, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "sh.md").write_text("## sh\n\n| a |\n|---|\n| 1 |\n\nCommand: `probetool bench --only sh`\n")
    (out / "lut.md").write_text("## lut\n\nCommand: `probetool bench --only lut --quick`\n")
    report = tmp_path / "BENCHMARKS.md"
    code, _, err = run_cli("-q", "bench", "--assemble", "--out", out, "--markdown", report)
    assert code == 0, err
    text = report.read_text()
    assert "Put together by" in text and text.index("## sh") < text.index("## lut")  # stage order, not file order
    # Unstamped sections get their date and machine once, written back.
    sh = (out / "sh.md").read_text()
    assert sh.rstrip().splitlines()[-1].startswith("Made on ") and "quick sizes" not in sh
    assert "quick sizes" in (out / "lut.md").read_text()
    code, _, _ = run_cli("-q", "bench", "--assemble", "--out", out, "--markdown", report)
    assert code == 0 and (out / "sh.md").read_text() == sh


def test_assemble_of_a_missing_section_is_an_input_error(run_cli, tmp_path):
    code, _, err = run_cli("bench", "--assemble", "--only", "sh", "--out", tmp_path)
    assert code == 2 and "run probetool bench --only sh first" in err


def test_crop_conditions_table_splits_by_blur_and_size_and_counts_the_targets_met():
    """Two sets pooled: sharp captures all within the targets, blurred small ones far off."""
    import numpy as np

    from probetool.bench.crop import _conditions_table

    def case(blur, r):
        return {"blur": blur, "capture": {"truth": (0.0, 0.0, r)}}

    names = ("probetool, 8-bit frame", "probetool, HDR (as after merge)")
    sharp = [case(0.0, 60.0)] * 10
    blurred = [case(1.5, 60.0)] * 4 + [case(1.5, 300.0)] * 2
    good, bad = (0.1, 0.1, 0.3), (3.0, 2.0, 0.3)
    groups = [(sharp, {n: [good] * 10 for n in names}),
              (blurred, {n: [bad] * 4 + [good] * 2 for n in names})]
    lines = _conditions_table(groups, names)
    rows = {tuple(c.strip() for c in line.strip("|").split("|")[:2]): line for line in lines[2:]}
    assert len(rows) == 2 * 5  # blur 0, blur 1.5, its two radius halves, all — per encoding
    assert rows["HDR (as after merge)", "blur 0 px (10)"].endswith("| 0 | 0 | 4 of 4 |")
    assert rows["HDR (as after merge)", "blur 1.5 px, r < 150 px (4)"].endswith("| 4 | 4 | 0 of 4 |")
    assert rows["8-bit frame", "blur 1.5 px, r ≥ 150 px (2)"].endswith("| 0 | 0 | 4 of 4 |")
    assert rows["8-bit frame", "all (16)"].endswith("| 4 | 4 | 2 of 4 |")  # medians in, p95s out
    assert np.isfinite(float(rows["8-bit frame", "all (16)"].split("|")[3]))


def test_crop_floor_starts_the_rim_step_stage_on_the_true_circle_and_drops_unfittable_captures():
    """The benchmark's floor rows: the rim-step stage started on the truth of a pure step
    (uniform environment, 0.7 px blur, noise) lands within 0.1 px of the centre and 0.5 % of the
    radius on both images (measured 0.013 / 0.009 px, 0.21 / 0.33 %: the pure-step bias of a
    blurred rim); a flat frame, where no step can be fitted, is dropped and counted."""
    import numpy as np

    from probetool.bench.crop import FLOOR, _floor_groups, make_capture

    ball = make_capture(np.ones((64, 128, 3), np.float32), np.random.default_rng(1), width=480, height=360,
                        radius=80.0, blur_px=0.7, noise=True)
    flat = {"truth": (240.0, 180.0, 80.0), "frame": np.full((360, 480, 3), 0.5, np.float32),
            "hdr": np.full((360, 480, 3), 0.2, np.float32)}
    groups, dropped = _floor_groups([([{"blur": 0.7, "capture": ball}, {"blur": 0.0, "capture": flat}], {})])
    kept, rows = groups[0]
    assert dropped == 1 and len(kept) == 1 and kept[0]["capture"] is ball
    for name in FLOOR:
        (centre, radius, _), = rows[name]
        assert centre < 0.1 and radius < 0.5, (name, centre, radius)


def test_crop_clipping_sentence_splits_the_8bit_detections_by_the_warning():
    """Fractions 1.0 and 0.5 are warned about (the threshold is inclusive); 0.2 and an unknown
    fraction (no detection) are not."""
    from probetool.bench.crop import _clipping_text

    name = "probetool, 8-bit frame"
    cases = [{"clipped": {("display", True): f}} for f in (1.0, 0.5, 0.2, None)]
    rows = [(0.1, 0.8, 0.0), (0.1, 0.4, 0.0), (0.1, 0.1, 0.0), (float("inf"), float("inf"), 0.0)]
    text = _clipping_text([(cases, {name: rows})], name)
    assert "warned 2: radius error median 0.600 %, 1 over 0.5 %" in text
    assert "not warned 2: radius error median inf %, 1 over 0.5 %" in text


def test_bootstrap_intervals_cover_the_true_statistics():
    """Percentile-bootstrap 90 % intervals of the median and p95, over 200 samples of 100
    exponential draws: they hold the population's values (ln 2 and ln 20) about 90 % of the
    time (stated: 80–97 %; the percentile bootstrap under-covers a tail quantile a little), and
    always the sample's own; on constant errors they shrink to the constant; misses (inf) push
    the upper end of the p95 to inf."""
    import numpy as np

    from probetool.bench.crop import bootstrap_intervals

    rng = np.random.default_rng(3)
    hits = np.zeros(2)
    for _ in range(200):
        draws = rng.exponential(1.0, 100)
        (m_lo, m_hi), (p_lo, p_hi) = bootstrap_intervals(draws, resamples=500, seed=int(rng.integers(1 << 30)))
        hits += [m_lo <= np.log(2.0) <= m_hi, p_lo <= np.log(20.0) <= p_hi]
        assert m_lo <= np.median(draws) <= m_hi and p_lo <= np.percentile(draws, 95) <= p_hi
    assert np.all((hits / 200 >= 0.8) & (hits / 200 <= 0.97)), hits / 200
    assert bootstrap_intervals(np.full(50, 0.3)) == ((0.3, 0.3), (0.3, 0.3))
    with_misses = np.concatenate([np.full(90, 0.2), np.full(10, np.inf)])
    assert bootstrap_intervals(with_misses)[1][1] == np.inf and bootstrap_intervals(with_misses)[0][1] == 0.2


def test_crop_uncertainty_calibration_counts_errors_within_multiples_of_the_reported_uncertainty():
    """Centre errors 0.05, 0.15, 0.25, 0.35 px against an uncertainty of 0.1 px: 25 % within 1×, 50 %
    within 2×, 75 % within 3×; radius errors 0.1 … 0.7 % of r = 50 px (0.05 … 0.35 px) against 0.05 px:
    25 %, 25 % and 50 %. A miss (inf) and a detection without an uncertainty are left out.
    Spearman's ρ of monotone data is ±1, ties share their mean rank, and a constant has none."""
    import numpy as np

    from probetool.bench.crop import _uncertainty_calibration, rank_correlation

    assert rank_correlation(np.arange(9.0), np.arange(9.0) ** 3) == 1.0
    assert rank_correlation(np.arange(9.0), -np.exp(np.arange(9.0))) == -1.0
    assert rank_correlation([1.0, 2.0, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0]) == pytest.approx(np.sqrt(0.9))
    assert np.isnan(rank_correlation(np.arange(4.0), np.full(4, 0.1)))
    names = ("probetool, 8-bit frame", "probetool, HDR (as after merge)")

    def cases(spreads):
        return [{"uncertainty": {("display", True): s, ("linear", True): s}, "capture": {"truth": (0.0, 0.0, 50.0)}}
                for s in spreads]

    rows = [(e, 2.0 * e, 0.0) for e in (0.05, 0.15, 0.25, 0.35, np.inf, 0.5)]
    text = _uncertainty_calibration([(cases([(0.1, 0.05)] * 5 + [(None, None)]), {n: rows for n in names})], names)
    assert text.count("(4 detections)") == 4
    assert text.count("25 % within 1×, 50 % within 2×, 75 % within 3×") == 2
    assert text.count("25 % within 1×, 25 % within 2×, 50 % within 3×") == 2
    assert "error / uncertainty median 2.00" in text and "error / uncertainty median 4.00" in text
    varying = cases([(s, s) for s in (0.1, 0.2, 0.3, 0.4, 0.5)] + [(None, None)])
    assert _uncertainty_calibration([(varying, {n: rows for n in names})], names).count(
        "rank correlation with the error 1.00") == 4
