"""evidence.demo_page: docs/results/demo.md from `trainer evaluate`'s metrics.json and printed table (real
files, a report built by hand in evaluate's format), with the provenance block; missing inputs refused."""

from __future__ import annotations

import json
import re
from pathlib import Path

from evidence.demo_page import evaluate_table, main

TABLE = """Depth maps: GT depth resized to the prediction's size by nearest neighbour (as CasMVSNet's per-stage GT).

| scene | valid px | MAE | <= 2.432 (0.8 int.) % | <= 4.864 (1.6 int.) % | <= 9.728 (3.2 int.) % |
|---|---|---|---|---|---|
| scene002 | 324651 | 14.6905 | 52.44 | 65.93 | 75.26 |
| overall (pooled) | 324651 | 14.6905 | 52.44 | 65.93 | 75.26 |

| scene | acc. | comp. | overall |
|---|---|---|---|
| scene002 | 1.2530 | 2.5800 | 1.9165 |
| mean | 1.2530 | 2.5800 | 1.9165 |

wrote work/demo/metrics.json
"""


def evaluate_report() -> dict:
    """What `trainer evaluate` writes for one scene (the keys the page reads, and a few more)."""
    depth_scene = {"protocol": "depth", "scene": "scene002", "n_valid": 324651, "mae": 14.6905}
    depth_scene |= {"threshold_intervals": [0.8, 1.6, 3.2], "within": [0.5244, 0.6593, 0.7526]}
    cloud = {"protocol": "dtu", "scene": "scene002", "accuracy": 1.253, "completeness": 2.58, "overall": 1.9165}
    return {
        "pred": "work/demo/pred",
        "data": "work/demo-data",
        "depth": {"note": "GT depth resized", "scenes": [depth_scene], "overall": dict(depth_scene)},
        "clouds": {"scenes": [cloud], "mean": {"dtu": {k: cloud[k] for k in ("accuracy", "completeness", "overall")}}},
        "settings": {"spacing": 0.2},
    }


def test_the_demo_page_holds_the_evaluated_table_and_where_it_comes_from(tmp_path: Path):
    work = tmp_path / "work" / "demo"
    work.mkdir(parents=True)
    (work / "metrics.json").write_text(json.dumps(evaluate_report()))
    (work / "metrics.md").write_text(TABLE)
    doc = tmp_path / "docs" / "results" / "demo.md"
    argv = ["--metrics", str(work / "metrics.json"), "--table", str(work / "metrics.md"), "--doc", str(doc)]
    assert main([*argv, "--command", "make all SEED=1"]) == 0
    text = doc.read_text()
    assert text.startswith("# Results: the demo (`make all`)")
    assert evaluate_table(TABLE) in text  # the table as evaluate printed it...
    assert "| scene002 | 324651 | 14.6905 | 52.44 | 65.93 | 75.26 |" in text
    assert "| mean | 1.2530 | 2.5800 | 1.9165 |" in text
    assert "wrote work/demo/metrics.json" not in text  # ...without its closing line
    assert "- command: `make all SEED=1`" in text
    assert "- scored: 1 test scene of work/demo-data, predictions work/demo/pred" in text
    assert re.search(r"- code: commit ([0-9a-f]{40}|unknown) \(", text)
    assert re.search(r"- machine: .+, \d+ cores, .+, torch ", text)
    assert re.search(r"- date: \d{4}-\d\d-\d\dT", text)


def test_the_demo_page_refuses_missing_or_foreign_inputs(tmp_path: Path, capsys):
    doc = tmp_path / "demo.md"
    (tmp_path / "metrics.md").write_text(TABLE)
    missing = tmp_path / "metrics.json"
    assert main(["--metrics", str(missing), "--table", str(tmp_path / "metrics.md"), "--doc", str(doc)]) == 1
    assert str(missing) in capsys.readouterr().err
    missing.write_text(json.dumps({"runs": []}))
    assert main(["--metrics", str(missing), "--table", str(tmp_path / "metrics.md"), "--doc", str(doc)]) == 1
    assert "not a `trainer evaluate` report" in capsys.readouterr().err
    missing.write_text(json.dumps(evaluate_report()))
    assert main(["--metrics", str(missing), "--table", str(tmp_path / "nothing.md"), "--doc", str(doc)]) == 1
    assert "nothing.md" in capsys.readouterr().err
    assert not doc.exists()
