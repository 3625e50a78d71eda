"""`rover calibrate`'s command line: where it writes, what it fits to, its errors.

- a plain run writes a new file (./calibration.toml), never the shipped
  configs/calibration/paper.toml, and refuses to overwrite an existing file without --force
  (checked before the fit runs);
- the target row comes from a file the user gives (--target FILE.toml: the cells of the
  paper's row, services.lab.paper.CALIBRATION_ROW), the paper's row by default; a bad file
  is one line naming the file and the field;
- a bad option is one line naming it, no traceback.

Every fit here is tiny (one evaluation of 1 m runs, one seed, --serial: no Dask cluster).
"""

from __future__ import annotations

import argparse
import math
import re
import signal
import subprocess
import sys
import tomllib

import pytest

from services.config import CONFIG_DIR, ConfigError
from services.lab import calibrate
from services.lab.calibration_target import PAPER_TARGET, load_target
from services.lab.paper import CALIBRATION_ROW, CALIBRATION_SPEED
from services.plant.calibration import load_calibration
from tests.conftest import terminal_sigint, wait_until

SHIPPED = CONFIG_DIR / "calibration" / "paper.toml"
TINY = ["--serial", "--max-evals", "1", "--distance", "1", "--seeds", "0", "--quiet"]


def rover_calibrate(cwd, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", "calibrate", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=180)


@pytest.fixture
def shipped_fit():
    """The shipped fit's bytes; put back if a run changed them (and the test fails)."""
    before = SHIPPED.read_bytes()
    try:
        yield before
    finally:
        if SHIPPED.read_bytes() != before:
            SHIPPED.write_bytes(before)
            pytest.fail(f"{SHIPPED} was overwritten (restored)")


def one_line_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rover calibrate: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_the_default_output_is_a_new_file_not_the_shipped_fit():
    parser = argparse.ArgumentParser()
    calibrate.configure(parser)
    out = parser.parse_args([]).out
    assert not out.is_absolute() and out.resolve() != SHIPPED.resolve()
    assert CONFIG_DIR.resolve() not in out.resolve().parents


def test_a_plain_run_writes_a_new_file_and_never_overwrites_without_force(tmp_path, shipped_fit):
    first = rover_calibrate(tmp_path, *TINY)
    assert first.returncode == 0, first.stdout + first.stderr
    written = tmp_path / "calibration.toml"
    assert load_calibration(str(written)).fit.evaluations == 1
    assert SHIPPED.read_bytes() == shipped_fit  # the committed fit is untouched
    text = written.read_text()
    again = rover_calibrate(tmp_path, *TINY)  # refused before any fit runs
    one_line_error(again, f"--out {written.name} exists", "--force")
    assert written.read_text() == text
    forced = rover_calibrate(tmp_path, *TINY, "--force")
    assert forced.returncode == 0, forced.stdout + forced.stderr
    assert written.read_text() != text  # a new [fit] record (its date and wall time)


TARGET = """\
[target]
source = "a lab's own sand box"
v_ref = 0.4
[[target.cells]]
mode = "open"
side = "left"
fx_mean = 5.0
fx_std = 1.0
[[target.cells]]
mode = "open"
side = "right"
fx_mean = -4.0
fx_std = 1.5
[[target.cells]]
mode = "decel"
side = "left"
fx_mean = -2.0
fx_std = 2.0
[[target.cells]]
mode = "decel"
side = "right"
fx_mean = 1.0
fx_std = 0.5
"""


def test_the_paper_target_is_the_papers_row():
    assert PAPER_TARGET.v_ref == CALIBRATION_SPEED and PAPER_TARGET.row() == CALIBRATION_ROW


def test_a_target_file_gives_the_row(tmp_path):
    (tmp_path / "t.toml").write_text(TARGET)
    target = load_target(tmp_path / "t.toml")
    assert target.v_ref == 0.4 and target.source == "a lab's own sand box"
    assert target.row() == {("open", "left"): (5.0, 1.0), ("open", "right"): (-4.0, 1.5),
                            ("decel", "left"): (-2.0, 2.0), ("decel", "right"): (1.0, 0.5)}


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("fx_std = 0.5", "fx_std = 0.0"), r"t\.toml \[target\].*`\$\.cells\[3\]\.fx_std`"),
    (lambda t: t.replace("fx_mean = 5.0", "fx_mean = 5.0\nfx_sd = 1.0"), r"t\.toml \[target\].*fx_sd"),
    (lambda t: t.replace('side = "right"\nfx_mean = 1.0', 'side = "left"\nfx_mean = 1.0'),
     r"t\.toml \[target\]: cells\[3\] repeats \(decel, left\)"),
    (lambda t: t.replace('mode = "decel"\nside = "right"', 'mode = "kinematic"\nside = "right"'),
     r"t\.toml \[target\]: cells\[3\] is \(kinematic, right\)"),
    (lambda t: t[:t.rindex("[[target.cells]]")], r"t\.toml \[target\]: no cell for \(decel, right\)"),
    (lambda t: t.replace("v_ref = 0.4", "v_ref = -0.4"), r"t\.toml \[target\].*v_ref"),
    (lambda t: t.replace("target", "row"), r"t\.toml: missing section \[target\]"),
])
def test_a_bad_target_file_names_the_file_and_the_field(tmp_path, edit, message):
    (tmp_path / "t.toml").write_text(edit(TARGET))
    with pytest.raises(ConfigError, match=message):
        load_target(tmp_path / "t.toml")


def test_the_fit_is_scored_against_the_given_target(tmp_path, shipped_fit):
    (tmp_path / "t.toml").write_text(TARGET)
    result = rover_calibrate(tmp_path, *TINY, "--target", "t.toml", "--out", "lab.toml")
    assert result.returncode == 0, result.stdout + result.stderr
    cal = load_calibration(str(tmp_path / "lab.toml"))
    target = load_target(tmp_path / "t.toml").row()
    assert cal.fit.v_ref == 0.4
    assert {(c.mode, c.side): (c.paper_mean, c.paper_std) for c in cal.fit.cells} == target
    for c in cal.fit.cells:
        assert c.residual == pytest.approx((c.sim_mean - c.paper_mean) / c.paper_std)
    spread = [math.log2(c.sim_std / c.paper_std) for c in cal.fit.cells if c.mode == "open"]
    assert cal.fit.objective == pytest.approx(sum(c.residual ** 2 for c in cal.fit.cells)
                                              + sum(x * x for x in spread))
    assert "a lab's own sand box" in (tmp_path / "lab.toml").read_text()
    assert SHIPPED.read_bytes() == shipped_fit


@pytest.mark.parametrize("args, fragments", [
    (["--max-evals", "0"], ["--max-evals 0"]),
    (["--seeds", "-1"], ["--seeds -1"]),
    (["--distance", "0"], ["--distance 0"]),
    (["--out", "."], ["--out .: a directory"]),
    (["--target", "missing.toml"], ["missing.toml", "no such config file"]),
    (["--scenario", "missing.toml"], ["missing.toml"]),
])
def test_a_bad_option_is_one_line_naming_it(tmp_path, args, fragments):
    one_line_error(rover_calibrate(tmp_path, "--serial", *args), *fragments)


def test_the_target_file_format_is_the_one_documented(tmp_path):
    """docs/calibration.md shows a target file; it loads, and it is the paper's row."""
    from tests.conftest import ROOT

    doc = (ROOT / "docs" / "calibration.md").read_text()
    block = doc.split("```toml\n[target]", 1)[1].split("```", 1)[0]
    (tmp_path / "paper.toml").write_text("[target]" + block)
    target = load_target(tmp_path / "paper.toml")
    assert target.row() == CALIBRATION_ROW and target.v_ref == CALIBRATION_SPEED
    assert tomllib.loads("[target]" + block)["target"]["source"]


def test_ctrl_c_writes_the_best_set_of_the_evaluations_done_and_says_so(tmp_path):
    out_log = tmp_path / "out.txt"
    with out_log.open("w") as stdout:
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", "calibrate", "--serial",
                                 "--max-evals", "40", "--distance", "1", "--seeds", "0"],
                                cwd=tmp_path, stdout=stdout, stderr=subprocess.PIPE, text=True,
                                preexec_fn=terminal_sigint)
        try:  # two evaluations printed: then a Ctrl-C
            assert wait_until(lambda: out_log.read_text().count("J=") >= 2, timeout=120)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 130, out_log.read_text() + err
    done = re.search(r"calibrate: interrupted, (\d+) of 40 evaluations done", err)
    assert done and int(done[1]) >= 2, err
    fit = load_calibration(str(tmp_path / "calibration.toml")).fit
    assert fit.evaluations == int(done[1]) and "interrupted" in fit.optimiser
