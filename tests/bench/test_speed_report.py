"""bench.speed_report: docs/results/speed.md from the benchmarks' kept output (lines made by the benchmarks'
own format functions, real files), the goals' verdicts, the provenance, and `run` with real child processes:
a record kept per benchmark, a failing one leaving its previous record. bench is not an installed package, so
everything of it runs in a child process from the repository root (as `make bench` runs it)."""

from __future__ import annotations

import json
import platform
import re
import subprocess
import sys
from pathlib import Path

from evidence.provenance import collect
from tests.base import REPO

# bench.predict's report line (its print in main), at 1152x864 float32 and bf16.
PREDICT = (
    "predict 1152x864{amp}, 5 views per sample, 25 views on auto (torch 2.13.0+cpu, 2 threads, load average 1.0,"
    " compiled CPU variance kernel on): {seconds} s per view (incl. model load and writing); peak RSS {rss} GB;"
    " 333 GFLOP per view, 74.1 GFLOP/s"
)
# The lines of bench.train's summary (summary_line) and bench.train_step's report (bench.timing.report_steps).
FORMATTED = """
import json, torch
from bench.timing import Timing, report_steps
from bench.train import summary_line
def step(what, walls):
    report_steps(what, (640, 512), torch.device("cpu"), Timing(walls, walls), 1)
step("supervised step (amp bf16)", [4.05, 3.31])
step("supervised step", [5.06, 4.58])
print(summary_line("160x128", {"median": 0.266, "best": 0.243, "rss": 0.58}, {"median": 1.09, "best": 1.0, "rss": 0.85}))
print(summary_line("640x512", {"median": 6.1, "best": 5.0, "rss": 3.26}, {"median": 15.08, "best": 13.88, "rss": 3.82}))
"""


def python(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=120)


def record(name: str, outputs: list[tuple[str, str]]) -> dict:
    runs = [{"command": command, "output": output, "wall_s": 12.0} for command, output in outputs]
    return {"name": name, "provenance": collect(f"python -m bench.speed_report --bench {name}"), "runs": runs}


def test_the_speed_page_sets_the_figures_against_the_goals_with_their_provenance(tmp_path: Path):
    out, doc = tmp_path / "bench", tmp_path / "docs" / "speed.md"
    out.mkdir()
    bf16_step, f32_step, small, large = python("-c", FORMATTED).stdout.splitlines()
    records = {
        "train": record("train", [("python -m bench.train --sizes 160x128,640x512", f"== child lines\n{small}\n{large}\n")]),
        "predict": record("predict", [("python -m bench.predict --size 1152x864", PREDICT.format(amp="", seconds="4.05", rss="1.59"))]),
        "bf16": record(
            "bf16",
            [
                ("python -m bench.train_step --size 640x512 --amp bf16", bf16_step),
                ("python -m bench.train_step --size 640x512 --amp none", f32_step),
                ("python -m bench.predict --size 1152x864 --amp bf16", PREDICT.format(amp=" (amp bf16)", seconds="2.67", rss="1.58")),
                ("python -m bench.predict --size 1152x864 --amp none", PREDICT.format(amp="", seconds="4.62", rss="1.62")),
            ],
        ),
        "synth": record("synth", [("python -m bench.synth", "view (all lights + depth): 0.540 s  [goal < 1 s on one core]\n")]),
    }  # fmt: skip
    for name, content in records.items():
        (out / f"{name}.json").write_text(json.dumps(content))
    done = python("-m", "bench.speed_report", "--report-only", "--out", str(out), "--doc", str(doc))
    assert done.returncode == 0, done.stderr
    text = doc.read_text()
    assert "| supervised step, 160x128 | 0.266 s (best 0.243), 0.58 GB | <= 0.5 s | met |" in text
    assert "| supervised step, 640x512 | 6.100 s (best 5.000), 3.26 GB | <= 5.7 s, <= 4 GB | missed |" in text
    # 1.09 / 0.266 = 4.10 supervised steps
    semi = "| semi-supervised step (all four terms), 160x128 | 1.090 s (best 1.000), 0.85 GB: 4.10 supervised steps"
    assert f"{semi} | <= 1.5 supervised steps | missed |" in text
    row = (
        "| inference (`trainer predict`), 1152x864, 5 views | 4.05 s/view, 1.59 GB; 333 GFLOP per view at 74.1 GFLOP/s"
    )
    assert f"{row} | <= 5 s/view, <= 2 GB | met |" in text
    # bf16 beside float32: the medians (bench.timing's median of the walls) and the predict lines
    assert "| training step, 640x512 | 3.680 s (best 3.310), " in text and "| 4.820 s (best 4.580), " in text
    assert "| inference, 1152x864 | 2.67 s/view, 1.58 GB | 4.62 s/view, 1.62 GB |" in text
    # quoted as printed; the ones not measured named with the command that measures them
    assert "```\nview (all lights + depth): 0.540 s  [goal < 1 s on one core]\n```" in text
    assert "Not measured yet: `make bench BENCH=stylegen`." in text and "BENCH=eval`" in text
    # the provenance of each record, and of the page
    assert text.count("- command: `python -m bench.speed_report --bench ") == 4
    assert re.search(
        r"Measured by `python -m bench.train --sizes 160x128,640x512` on \d{4}-\d\d-\d\dT.* at commit ", text
    )
    assert re.search(r"- machine: .+, \d+ cores, .+, torch ", text)
    assert f"This page: `python -m bench.speed_report --report-only --out {out} --doc {doc}`" in text


RUN = """
import sys
import bench.speed_report as s
s.BENCHES["synth"] = s.Bench("stand-in", ((sys.argv[1],),))
sys.exit(s.main(sys.argv[2:]))
"""


def test_run_keeps_each_benchmarks_output_and_a_failure_keeps_the_previous_record(tmp_path: Path):
    """Real child processes: `python -m platform` stands in for a benchmark; a module that does not exist fails."""
    out, doc = tmp_path / "bench", tmp_path / "speed.md"
    args = ["--bench", "synth", "--out", str(out), "--doc", str(doc)]
    done = python("-c", RUN, "platform", *args)
    assert done.returncode == 0, done.stderr
    kept = json.loads((out / "synth.json").read_text())
    assert kept["runs"][0]["command"] == "python -m platform"
    assert kept["runs"][0]["output"].strip() == platform.platform()
    assert kept["provenance"]["command"] == "python -m bench.speed_report --bench synth"
    assert (
        "`python -m platform`" in doc.read_text() and "Not measured yet: `make bench BENCH=train`." in doc.read_text()
    )
    failed = python("-c", RUN, "bench.no_such_benchmark", *args)
    assert failed.returncode == 1 and "bench.no_such_benchmark failed (exit 1)" in failed.stderr
    assert json.loads((out / "synth.json").read_text()) == kept
    refused = python("-m", "bench.speed_report", "--bench", "nothing", "--out", str(out))
    assert refused.returncode == 2 and "invalid choice: 'nothing'" in refused.stderr
