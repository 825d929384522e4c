"""docs/results.md and the README's results table are generated from the committed references."""

from benchmarks import results


def test_the_results_page_and_the_readme_table_are_current(capsys):
    assert results.main(["--check"]) == 0


def test_a_stale_page_is_reported(tmp_path, monkeypatch, capsys):
    page = tmp_path / "results.md"
    page.write_text(results.results_page().replace("| eba |", "| eba (edited by hand) |", 1))
    monkeypatch.setattr(results, "RESULTS", page)
    monkeypatch.setattr(results, "ROOT", tmp_path)
    readme = tmp_path / "README.md"
    readme.write_text(results.README.read_text())
    monkeypatch.setattr(results, "README", readme)
    assert results.main(["--check"]) == 1
    assert "stale: results.md" in capsys.readouterr().err


def test_the_readme_table_is_table_1_of_the_full_drive_beside_the_paper():
    table = results.readme_table().splitlines()
    assert table[0].startswith("| method | m_gps |") and table[0].endswith("| paper m_gps | paper m_gt |")
    eba = next(line for line in table if line.startswith("| eba |"))
    assert eba.endswith("| 2.48 | 5.49 |")  # the paper's Table 1


def test_the_readme_limits_are_the_limit_study_per_drive():
    table = results.readme_limits().splitlines()
    assert table[0].startswith("| drive |") and table[0].endswith("| smoother limit | lag limit (39 kf) | filter limit |")
    rows = [line.strip("|").split("|") for line in table[2:]]
    assert {r[0].strip() for r in rows} >= {"paper", "quick", "kitti00", "kitti07", "suburban"}
    for r in rows:  # offline below a window's below causal, all ratios to the GPS's own error
        smoother, lag, filter_ = float(r[-3]), float(r[-2]), float(r[-1])
        assert 0.3 < smoother < lag < filter_ < 1.2, r
