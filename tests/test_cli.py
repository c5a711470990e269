"""The command lines on bad input: one line naming the input, exit code 2, before any compute
where it can be; nothing silently wrong, nothing lost (concurrent writers and an interrupted
save with real processes)."""
import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from lfm3d import geometry, matching, realdata, report
from lfm3d.__main__ import main
from lfm3d.experiments import models, nbrun, photos, release
from lfm3d.io import CorruptFileError

T = realdata.TEMPLE_DIR
ROOT = Path(__file__).resolve().parents[1]
K = ["1520.4", "0", "302.32", "0", "1525.9", "246.87", "0", "0", "1"]
BOX = ["150", "50", "450", "430"]


def run_main(argv, capsys, entry=main):
    """(exit code, stdout, stderr lines) of a CLI entry point; an argparse exit counts as its code."""
    try:
        rc = entry(argv)
    except SystemExit as e:
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err.strip().splitlines()


def refused(argv, capsys, message, entry=main):
    rc, _, err = run_main(argv, capsys, entry)
    assert rc == 2 and len(err) == 1 and message in err[0], (rc, err)
    return err[0]


def no_compute(monkeypatch):
    """Any feature extraction or model load is a failure: the refusal must come first."""
    def boom(*a, **k):
        raise AssertionError("computed before refusing")
    monkeypatch.setattr(matching.features, "extract", boom)
    monkeypatch.setattr(photos, "photo_matcher", boom)


def temple(i: int) -> str:
    return str(T / f"templeSR000{i}.png")


# ------------------------------------------------------------------ silent wrong numbers, data loss
@pytest.mark.parametrize("k0, message", [
    (["4.2"], "focal length 4.2 pixels is implausible"),
    (["1e-3"], "between 0.1x and 20x the longer side"),
    (["1520", "0", "5000", "0", "1520", "-4000", "0", "0", "1"], "principal point (5000.0, -4000.0) is outside"),
])
def test_impossible_intrinsics_are_refused_before_matching(tmp_path, capsys, monkeypatch, k0, message):
    no_compute(monkeypatch)
    line = refused(["match", temple(1), temple(3), "--out", str(tmp_path / "x.png"), "--model", "pretrained",
                    "--K0", *k0, "--K1", *k0], capsys, message)
    assert line.startswith("lfm3d match: --K0")


def test_the_plausible_focal_range_admits_the_temple_calibration():
    K0 = matching.intrinsics([float(v) for v in K], (480, 640))
    assert np.allclose(K0[0], [1520.4, 0, 302.32])


def test_an_output_that_is_an_input_or_the_other_output_is_refused(tmp_path, capsys, monkeypatch):
    no_compute(monkeypatch)
    photo = tmp_path / "a.png"
    shutil.copy(temple(1), photo)
    before = photo.read_bytes()
    refused(["match", str(photo), temple(2), "--out", str(photo), "--model", "pretrained"], capsys,
            "is the same file as image0")
    assert photo.read_bytes() == before
    out = tmp_path / "m.png"
    refused(["match", str(photo), temple(2), "--out", str(out), "--json", str(out), "--model", "pretrained"], capsys,
            "--json")
    assert not out.exists()


def _writer(path: str, worker: int, n: int) -> None:
    for k in range(n):
        report.update_results(path, [report.Record("t", f"row {worker} {k}", "s", "acc@5", 1.0, 0.0, 2.0, "smoke", 0)])


def test_concurrent_writers_of_results_json_lose_no_record(tmp_path):
    """Two processes, 200 updates each, one file: all 400 records kept (read-merge-write locked)."""
    path = str(tmp_path / "results.json")
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_writer, args=(path, w, 200)) for w in (0, 1)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    assert len(report.load_results(path)) == 400


def test_a_truncated_jpeg_is_refused(tmp_path, capsys, monkeypatch):
    no_compute(monkeypatch)
    full = tmp_path / "full.jpg"
    cv2.imwrite(str(full), cv2.imread(temple(1)), [cv2.IMWRITE_JPEG_QUALITY, 95])
    cut = tmp_path / "t.jpg"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size * 2 // 5])
    assert cv2.imread(str(cut)) is not None            # OpenCV alone takes it (a grey lower part)
    refused(["match", str(cut), temple(2), "--out", str(tmp_path / "m.png"), "--model", "pretrained"], capsys,
            f"image {cut} is truncated or damaged")


def test_a_card_copied_under_another_models_name_is_refused(tmp_path):
    for suffix in (".json", ".safetensors"):
        shutil.copy(models.models_dir() / f"matcher-sg-nocs-shoe-seed1{suffix}",
                    tmp_path / f"matcher-sg-nocs-shoe-seed0{suffix}")
    with pytest.raises(CorruptFileError, match="is the card of 'matcher-sg-nocs-shoe-seed1', not of"):
        models.read_card("matcher-sg-nocs-shoe-seed0", folder=tmp_path)


SLOW_SAVE = """
import sys, time
from pathlib import Path
import matplotlib.figure
from lfm3d import plots
def slow(self, target, **kw):       # a save that has written half its bytes when it is killed
    (target.write if hasattr(target, "write") else open(target, "wb").write)(b"half a png")
    Path(sys.argv[2]).touch()
    time.sleep(60)
matplotlib.figure.Figure.savefig = slow
plots.save_figure(plots.plt.figure(), sys.argv[1])
"""


def test_sigkill_during_the_figure_save_leaves_the_previous_figure(tmp_path):
    out, started = tmp_path / "m.png", tmp_path / "started"
    out.write_bytes(b"the previous figure")
    child = subprocess.Popen([sys.executable, "-c", SLOW_SAVE, str(out), str(started)], cwd=ROOT)
    deadline = time.time() + 60
    while not started.exists() and time.time() < deadline and child.poll() is None:
        time.sleep(0.05)
    assert started.exists()
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert out.read_bytes() == b"the previous figure"


@pytest.mark.parametrize("resize", ["0", "-5", "15"])
def test_resize_below_16_is_refused_zero_included(tmp_path, capsys, monkeypatch, resize):
    no_compute(monkeypatch)
    refused(["match", temple(1), temple(2), "--out", str(tmp_path / "m.png"), "--model", "pretrained",
             "--resize", resize], capsys, "--resize must be at least 16 pixels")
