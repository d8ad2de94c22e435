"""Reports that cannot mislead: horizons kept apart, unique labels, the split really scored, no
stale files from an earlier run, run names, headers that match their columns."""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import pytest

from stabledrive.cli import main
from stabledrive.cli.eval import checkpoint_run_name


def _cli(*args: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return code, out.getvalue(), err.getvalue()


def _eval(cache: Path, out: Path, *extra: str) -> None:
    code, _, err = _cli("eval", "--cache", str(cache), "--out", str(out), *extra)
    assert code == 0, err


def _tables(markdown: str) -> list[list[str]]:
    """The Markdown tables of a report, each as its lines."""
    tables, current = [], []
    for line in markdown.splitlines() + [""]:
        if line.startswith("|"):
            current.append(line)
        elif current:
            tables.append(current)
            current = []
    return tables


def _assert_headers_match(markdown: str) -> None:
    tables = _tables(markdown)
    assert tables
    for table in tables:
        widths = {len(line.strip().strip("|").split("|")) for line in table}
        assert len(widths) == 1, table


@pytest.fixture(scope="module")
def runs(mini_cache_dir, tmp_path_factory) -> dict[str, Path]:
    """Reference-planner runs at 6 s and 3 s (two with the same name)."""
    root = tmp_path_factory.mktemp("runs")
    dirs = {"cv6": root / "cv6", "cv3": root / "cv3", "gt6": root / "a" / "gt",
            "gt6_again": root / "b" / "gt"}
    _eval(mini_cache_dir, dirs["cv6"], "--planner", "constant-velocity")
    _eval(mini_cache_dir, dirs["cv3"], "--planner", "constant-velocity", "--horizon-s", "3")
    _eval(mini_cache_dir, dirs["gt6"], "--planner", "gt")
    _eval(mini_cache_dir, dirs["gt6_again"], "--planner", "gt")
    return dirs


def test_3s_report_derives_its_wording_and_headers_match(runs):
    three = (runs["cv3"] / "metrics.md").read_text()
    assert "mean of six" not in three and "Avg. = mean of three" in three
    assert "Avg. = mean of six" in (runs["cv6"] / "metrics.md").read_text()
    for run in runs.values():
        _assert_headers_match((run / "metrics.md").read_text())


def test_compare_keeps_horizons_apart_and_labels_unique(runs, tmp_path):
    out = tmp_path / "cmp"
    code, _, err = _cli("eval", "compare", str(runs["cv6"]), str(runs["cv3"]), str(runs["gt6"]),
                        str(runs["gt6_again"]), "--out", str(out))
    assert code == 0, err
    markdown = (out / "comparison.md").read_text()
    sections = re.findall(r"^## (.*)$", markdown, flags=re.M)
    assert sections == ["6 s horizon: StableDrive paper style (value at each horizon; Avg. = "
                        "mean of six)", "6 s horizon: MomAD style (cumulative mean up to T s; "
                        "avg = mean of 1/2/3 s)", "3 s horizon: StableDrive paper style (value "
                        "at each horizon; Avg. = mean of three)", "3 s horizon: MomAD style "
                        "(cumulative mean up to T s; avg = mean of 1/2/3 s)"]
    tables = _tables(markdown)
    six, three = tables[0], tables[2]
    assert "| 6s |" in six[0] and "6s" not in three[0]
    # The 3 s run (69 samples) only in the 3 s table, the 6 s runs (57) only in the 6 s one.
    assert {row.split("|")[-2].strip() for row in six if "L2" in row} == {"57"}
    assert {row.split("|")[-2].strip() for row in three if "L2" in row} == {"69"}
    _assert_headers_match(markdown)
    labels = list(json.loads((out / "comparison.json").read_text()))
    assert len(labels) == len(set(labels)) == 4
    assert f"gt ({runs['gt6']})" in labels and f"gt ({runs['gt6_again']})" in labels


def test_compare_on_a_pdm_lite_run_says_so(runs, tmp_path):
    pdm = tmp_path / "pdm"
    pdm.mkdir()
    (pdm / "pdm_lite_metrics.json").write_text("{}")
    code, _, err = _cli("eval", "compare", str(runs["cv6"]), str(pdm), "--out",
                        str(tmp_path / "cmp"))
    assert code == 2 and "a pdm-lite run" in err and "not a finished" not in err
    assert len(err.strip().splitlines()) == 1


def test_out_holding_another_run_needs_overwrite_which_clears_it(mini_cache_dir, runs,
                                                                  tmp_path):
    out = tmp_path / "run"
    _eval(mini_cache_dir, out, "--planner", "stationary")
    (out / "detection.json").write_text("{}")  # an earlier run's detection files
    (out / "detections_abc.png").write_bytes(b"")
    code, _, err = _cli("eval", "--cache", str(mini_cache_dir), "--planner", "gt", "--out",
                        str(out))
    assert code == 2 and "holds another run" in err and "--overwrite" in err
    assert json.loads((out / "metrics.json").read_text())["name"] == "stationary"  # untouched
    _eval(mini_cache_dir, out, "--planner", "gt", "--overwrite")
    assert json.loads((out / "metrics.json").read_text())["name"] == "gt"
    assert not (out / "detection.json").exists() and not (out / "detections_abc.png").exists()
    # Files no run writes are never removed, even with --overwrite.
    (out / "notes.txt").write_text("mine")
    code, _, err = _cli("eval", "--cache", str(mini_cache_dir), "--planner", "gt", "--out",
                        str(out), "--overwrite")
    assert code == 2 and "notes.txt" in err and (out / "notes.txt").read_text() == "mine"
    # eval compare guards its --out the same way.
    code, _, err = _cli("eval", "compare", str(runs["cv6"]), "--out", str(runs["gt6"]))
    assert code == 2 and "holds another run" in err


def test_a_refused_overwrite_leaves_the_previous_run(mini_cache_dir, tmp_path):
    out = tmp_path / "run"
    _eval(mini_cache_dir, out, "--planner", "stationary")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    missing = tmp_path / "missing.npz"  # refused when the plans are read, after --overwrite
    code, _, err = _cli("eval", "--cache", str(mini_cache_dir), "--predictions", str(missing),
                        "--out", str(out), "--overwrite")
    assert code == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_subset_records_the_split_it_scored(mini_cache_dir, tmp_path):
    manifest = tmp_path / "lt.json"
    code, _, err = _cli("data", "lt-curate", "--cache", str(mini_cache_dir), "--split",
                        "mini_train", "--scene-rule", "off", "--out", str(manifest))
    assert code == 0, err
    _eval(mini_cache_dir, tmp_path / "lt", "--planner", "constant-velocity", "--subset",
          str(manifest))
    metrics = json.loads((tmp_path / "lt" / "metrics.json").read_text())
    assert metrics["split"] == "mini_train" and metrics["subset"] == str(manifest)
    assert "split: `mini_train`" in (tmp_path / "lt" / "metrics.md").read_text()
    code, _, err = _cli("eval", "--cache", str(mini_cache_dir), "--planner", "gt", "--subset",
                        str(manifest), "--split", "mini_val", "--out", str(tmp_path / "x"))
    assert code == 2 and "curated from split 'mini_train'" in err


def test_run_name_is_the_checkpoint_file_stem():
    assert checkpoint_run_name(Path("runs/x.pt")) == "x"
    assert checkpoint_run_name(Path("x.pt")) == "x"
    assert checkpoint_run_name(Path("runs/smm/checkpoint.pt")) == "smm"
