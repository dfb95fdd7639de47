"""The README's results table is the one the committed benchmark results make."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import results_table  # noqa: E402


def test_the_readme_s_table_is_current():
    proc = subprocess.run(
        [sys.executable, "scripts/results_table.py", "--check"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr


def test_every_row_reads_a_committed_file_and_quotes_its_command():
    table = results_table.table()
    for row in results_table.ROWS:
        data = json.loads((results_table.RESULTS / row.file).read_text())
        assert f"`{data['command']}`" in table
        assert row.cell(data) in table


def test_a_stale_or_unmarked_readme_is_told_apart():
    begin, end = results_table.BEGIN, results_table.END
    stale = f"# x\n{begin}\n| old | table |\n{end}\nrest\n"
    new = results_table.render(stale)
    assert new != stale and new.startswith(f"# x\n{begin}\n| what |") and new.endswith("rest\n")
    assert results_table.render(new) == new  # made anew, the same
    with pytest.raises(results_table.ResultsError, match="must hold"):
        results_table.render("# no markers\n")
    with pytest.raises(results_table.ResultsError, match="must hold"):
        results_table.render(f"{end}\n{begin}\n")


def test_a_missing_or_damaged_results_file_is_an_error_naming_it(tmp_path, monkeypatch):
    monkeypatch.setattr(results_table, "RESULTS", tmp_path)
    with pytest.raises(results_table.ResultsError, match="is missing"):
        results_table.table()
    for row in results_table.ROWS:
        (tmp_path / row.file).write_text("{not json")
    with pytest.raises(results_table.ResultsError, match="not readable JSON"):
        results_table.table()
