"""pipeline.ledger: the skip-when-complete steps with real subprocesses and files: skipped when recorded with the
same command line, the product exists and the files it depends on are unchanged, refused with another
command line, run again when a file it depends on changed, nothing recorded for a failed
or productless step, a standard output kept in its own file, and a chain that stops at its failing step."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pytest

from common.errors import DataError
from pipeline.ledger import Ledger, Step, StepFailed


def counting_step(counter: Path, name: str = "step") -> Step:
    """A real command that appends one line to ``counter`` each time it runs; ``counter`` is its product."""
    return Step(name, [sys.executable, "-c", f"open({str(counter)!r}, 'a').write('ran\\n')"], counter)


def test_ledger_skips_finished_steps_and_refuses_other_settings(tmp_path: Path):
    counter = tmp_path / "out.txt"
    ledger = Ledger(tmp_path / "stages.json", "test")
    ran = ledger.run(step := counting_step(counter), echo=False)
    skipped = ledger.run(step, echo=False)
    from_disk = Ledger(tmp_path / "stages.json", "test").run(step, echo=False)
    assert counter.read_text() == "ran\n"
    # the figure a run reports is the recorded one, so a resumed invocation reports the same (no double rounding)
    assert ran == skipped == from_disk == json.loads((tmp_path / "stages.json").read_text())["step"]["wall_s"]
    with pytest.raises(DataError, match="another command line") as refused:
        Ledger(tmp_path / "stages.json", "test").run(step._replace(argv=[*step.argv, "x"]), echo=False)
    assert str(tmp_path / "stages.json") in str(refused.value)
    counter.unlink()  # the product is gone: the step runs again
    ledger.run(step, echo=False)
    assert counter.read_text() == "ran\n"


def test_a_step_runs_again_when_a_file_it_depends_on_changed(tmp_path: Path):
    """An edited profile (a file the command line only names) makes a finished step run again; the file as it
    was skips it; an entry recorded before files were (no "depends") is taken as it is."""
    counter, profile = tmp_path / "out.txt", tmp_path / "demo.toml"
    profile.write_text("[fit-ae]\nlevels = [2, 1]\n")
    ledger_path = tmp_path / "stages.json"
    step = counting_step(counter)._replace(depends=(profile,))
    Ledger(ledger_path, "test").run(step, echo=False)
    Ledger(ledger_path, "test").run(step, echo=False)
    assert counter.read_text() == "ran\n"
    recorded = json.loads(ledger_path.read_text())["step"]["depends"]
    assert recorded == {"demo.toml": hashlib.sha256(profile.read_bytes()).hexdigest()}
    profile.write_text("[fit-ae]\nlevels = [3, 2, 1]\n")
    Ledger(ledger_path, "test").run(step, echo=False)
    assert counter.read_text() == "ran\nran\n"
    Ledger(ledger_path, "test").run(step, echo=False)  # recorded anew: skipped
    entries = json.loads(ledger_path.read_text())
    del entries["step"]["depends"]
    ledger_path.write_text(json.dumps(entries))
    profile.write_text("[fit-ae]\nlevels = [5, 4, 3, 2, 1]\n")
    Ledger(ledger_path, "test").run(step, echo=False)
    assert counter.read_text() == "ran\nran\n"


def test_ledger_records_nothing_for_a_failed_or_productless_step(tmp_path: Path):
    ledger = Ledger(tmp_path / "stages.json", "test")
    failing = [sys.executable, "-c", "import sys; print('bad input: x.pfm'); sys.exit(3)"]
    with pytest.raises(StepFailed, match=r"exit 3(.|\n)*bad input: x.pfm"):
        ledger.run(Step("fail", failing, tmp_path / "never"), echo=False)
    with pytest.raises(StepFailed, match="did not write"):
        ledger.run(Step("quiet", [sys.executable, "-c", "pass"], tmp_path / "never"), echo=False)
    assert not (tmp_path / "stages.json").exists()
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(DataError, match="unreadable step ledger"):
        Ledger(tmp_path / "broken.json", "test")


def test_a_kept_standard_output_is_the_product_and_the_log_holds_stderr(tmp_path: Path):
    """A step with ``stdout``: its standard output alone goes to that file, written once the step succeeded;
    its standard error to the log. A failing one leaves no such file."""
    ledger = Ledger(tmp_path / "steps.json", "test")
    printing = [sys.executable, "-c", "import sys; print('64x32'); print('photos are 60x30', file=sys.stderr)"]
    ledger.run(Step("size", printing, tmp_path / "size.txt", stdout=tmp_path / "size.txt"), echo=False)
    assert (tmp_path / "size.txt").read_text() == "64x32\n"
    assert ledger.log("size").read_text() == "photos are 60x30\n"
    failing = [sys.executable, "-c", "import sys; print('half'); sys.exit(1)"]
    with pytest.raises(StepFailed, match="table failed"):
        ledger.run(Step("table", failing, tmp_path / "t.md", stdout=tmp_path / "t.md"), echo=False)
    assert not (tmp_path / "t.md").exists() and "table" not in ledger.steps


def test_a_chain_stops_at_its_failing_step_with_that_steps_message(tmp_path: Path, capsys: pytest.CaptureFixture):
    """run_all: a progress line per step (complete ones skipped), and the first failure ends the chain: the
    steps after it do not run, the error names the step, its exit status and its log's last lines."""
    first, last = tmp_path / "first.txt", tmp_path / "last.txt"
    failing = Step("broken", [sys.executable, "-c", "import sys; sys.exit('error: scene7/cams/0.txt: no K')"], first)
    ledger = Ledger(tmp_path / "steps.json", "W")
    ledger.run(counting_step(first, "first"), echo=False)
    with pytest.raises(StepFailed, match=r"broken failed \(exit 1\); log .*broken\.log:\nerror: scene7/cams/0\.txt"):
        ledger.run_all([counting_step(first, "first"), failing, counting_step(last, "last")])
    assert first.read_text() == "ran\n" and not last.exists() and list(ledger.steps) == ["first"]
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["W [1/3] first: complete, skipped", f"W [2/3] broken: running (log {ledger.log('broken')})"]
    ledger.run_all([counting_step(first, "first"), counting_step(last, "last")])
    assert capsys.readouterr().out.splitlines()[-1].startswith("W [2/2] last: done in ")
