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


# ------------------------------------------------------------------ crashes
@pytest.mark.parametrize("model", sorted(photos.MODELS))
def test_every_model_matches_a_temple_pair(tmp_path, capsys, model):
    record = tmp_path / "m.json"
    rc, out, err = run_main(["match", temple(1), temple(2), "--out", str(tmp_path / "m.png"), "--json", str(record),
                             "--model", model, "--max-keypoints", "128", "--box0", *BOX, "--box1", *BOX,
                             "--K0", *K, "--K1", *K], capsys)
    assert rc == 0, err
    saved = json.loads(record.read_text())
    assert saved["model"] == model and len(saved["matches"]) > 0 and f"{model}: " in out


def test_a_large_photo_is_matched_at_1024_and_reported_in_its_own_pixels(tmp_path, capsys):
    """The temple view scaled 3.2x (2048x1536, its intrinsics with it) is matched at 1024x768 by
    default, with a note; keypoints and image sizes in the large photo's pixels, and the pose as
    the calibration says (views 1 and 2: 23 deg apart)."""
    big = []
    for i in (1, 2):
        path = tmp_path / f"big{i}.png"
        cv2.imwrite(str(path), cv2.resize(cv2.imread(temple(i)), (2048, 1536), interpolation=cv2.INTER_CUBIC))
        big.append(str(path))
    s = 3.2
    Kbig = [1520.4 * s, 0, s * (302.32 + 0.5) - 0.5, 0, 1525.9 * s, s * (246.87 + 0.5) - 0.5, 0, 0, 1]
    box = [str(float(v) * s) for v in BOX]
    record = tmp_path / "m.json"
    rc, out, err = run_main(["match", *big, "--out", str(tmp_path / "m.png"), "--json", str(record),
                             "--model", "pretrained", "--max-keypoints", "512", "--box0", *box, "--box1", *box,
                             "--K0", *map(str, Kbig), "--K1", *map(str, Kbig)], capsys)
    assert rc == 0, err
    assert any("note: matched at 1024x768" in line and "2048x1536" in line for line in err)
    saved = json.loads(record.read_text())
    assert saved["image_size0"] == [2048, 1536]
    kp = np.array(saved["keypoints0"])
    assert kp[:, 0].max() > 1024 and kp[:, 0].min() >= 150 * s - 4 and kp[:, 0].max() <= 450 * s + 4
    views = realdata.load_temple_views()
    truth = geometry.relative_pose(views[0].cam_from_world, views[1].cam_from_world)
    assert geometry.rotation_error_deg(truth[:3, :3], np.array(saved["R"])) < 3.0


def test_a_resize_above_the_pixel_limit_is_refused(tmp_path, capsys, monkeypatch):
    no_compute(monkeypatch)
    monkeypatch.setattr(matching, "resize_view", lambda *a: pytest.fail("resized"))   # a 7.5 GP allocation
    refused(["match", temple(1), temple(2), "--out", str(tmp_path / "m.png"), "--model", "pretrained",
             "--resize", "100000"], capsys, "megapixels; at most 4.2 are matched")


def test_a_box_of_the_whole_image_is_the_whole_image():
    rgb = realdata.read_rgb(T / "templeSR0001.png")
    assert matching.mask_from_box(rgb, (0, 0, 640, 480)).all()


@pytest.mark.parametrize("name", ["x.jpg", "x.txt"])
def test_a_figure_name_that_is_not_png_is_refused_first(tmp_path, capsys, monkeypatch, name):
    no_compute(monkeypatch)
    refused(["match", temple(1), temple(2), "--out", str(tmp_path / name), "--json", str(tmp_path / "m.json"),
             "--model", "pretrained"], capsys, "the figure is written as PNG; give a name ending in .png")


def test_a_figure_name_without_suffix_gets_png_and_says_so(tmp_path, capsys):
    rc, out, _ = run_main(["match", temple(1), temple(2), "--out", str(tmp_path / "x"), "--model", "pretrained",
                           "--max-keypoints", "64", "--box0", *BOX, "--box1", *BOX], capsys)
    assert rc == 0 and f"wrote {tmp_path / 'x.png'}" in out and (tmp_path / "x.png").exists()


@pytest.mark.parametrize("argv", [
    ["match", temple(1), temple(2), "--out", "m.png", "--scale", "bogus"],
    ["write-pairs", "--scale", "bogus"],
    ["write-homographies", "--scale", "bogus"],
])
def test_an_unknown_scale_is_one_line(capsys, argv):
    refused(argv, capsys, "unknown scale 'bogus'")


def test_nbrun_unknown_scale_and_seed_are_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(nbrun, "execute", lambda *a, **k: pytest.fail("a notebook ran"))
    for bad, message in ((["--scale", "bogus"], "unknown scale 'bogus'"), (["--seed", "-1"], "--seed: must lie in")):
        refused([*bad, "--only", "01", "--output-dir", str(tmp_path)], capsys, message, nbrun.main)


@pytest.fixture
def damaged_models(tmp_path, monkeypatch):
    """A copy of models/ with the finetuned 2D matcher's weights damaged, as LFM3D_MODELS."""
    folder = tmp_path / "models"
    shutil.copytree(models.models_dir(), folder)
    weights = folder / "matcher-sg-finetuned-generic-seed0.safetensors"
    weights.write_bytes(weights.read_bytes()[:-100])
    monkeypatch.setenv("LFM3D_MODELS", str(folder))
    return folder


def test_a_damaged_release_model_is_one_line_in_match_and_listed_by_release(tmp_path, capsys, damaged_models):
    refused(["match", temple(1), temple(2), "--out", str(tmp_path / "m.png"), "--model", "finetuned"], capsys,
            "matcher-sg-finetuned-generic-seed0.safetensors has sha256")
    rc, out, _ = run_main(["--list"], capsys, release.main)
    lines = out.splitlines()
    assert rc == 0 and len(lines) == len(release.NETWORKS) + len(release.MATCHERS)
    assert any(line.startswith("matcher-sg-finetuned-generic-seed0: damaged:") for line in lines)
    assert sum("damaged" in line for line in lines) == 1


def test_a_tiny_image_is_refused_before_the_depth_network(tmp_path, capsys, monkeypatch):
    no_compute(monkeypatch)
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((1, 1, 3), np.uint8))
    refused(["match", str(tiny), temple(2), "--out", str(tmp_path / "m.png"), "--model", "lfm3d-depth"], capsys,
            "is 1x1 pixels: at least 16 a side")


def test_render_pair_out_of_reach_band_and_huge_instance_are_one_line(tmp_path, capsys):
    out = str(tmp_path / "p.npz")
    refused(["render-pair", "--category", "shoe", "--instance", str(10 ** 30), "--out", out], capsys,
            "--instance: must lie in [0, 2**32)")
    refused(["render-pair", "--category", "shoe", "--min-angle", "179.9", "--max-angle", "180",
             "--image-size", "32", "--out", out], capsys, "render-pair: --min-angle 179.9 / --max-angle 180: no pair")


def test_write_pairs_unknown_category_is_refused_and_writes_nothing(capsys, monkeypatch):
    from lfm3d.experiments import datasets
    monkeypatch.setattr(datasets, "ensure_pairs", lambda *a, **k: pytest.fail("dataset made"))
    refused(["write-pairs", "--scale", "smoke", "--categories", "spaceship"], capsys,
            "--categories: invalid choice: 'spaceship'")


def test_pairs_file_wrong_field_types_folder_and_huge_number(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((60, 80, 3), np.uint8))
    K0 = [[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]]
    good = {"image0": "a.png", "image1": "a.png", "K0": K0, "K1": K0, "R_1_0": np.eye(3).tolist(),
            "t_1_0": [1.0, 0, 0]}
    cases = {"image1 must be a string": {**good, "image1": 5},
             "mask0 must be a string": {**good, "mask0": ["m.png"]},
             "t_1_0: expected 3 numbers": {**good, "t_1_0": [10 ** 400, 0, 0]}}
    for message, entry in cases.items():
        path = tmp_path / "pairs.json"
        path.write_text(json.dumps([entry]))
        with pytest.raises(ValueError, match=message):
            realdata.load_pairs_file(path)
    with pytest.raises(ValueError, match="the pairs file is a folder"):
        realdata.load_pairs_file(tmp_path)


def write_records(folder: Path, records) -> None:
    (folder / "results.json").write_text(json.dumps(records))


def test_nbrun_results_with_a_record_missing_fields_is_one_line(tmp_path, capsys):
    write_records(tmp_path, [{"table": "table1", "row": "x", "value": 1.0}])
    refused(["--results", "--output-dir", str(tmp_path)], capsys, "lacks the fields", nbrun.main)


# ------------------------------------------------------------------ messages
def test_one_intrinsics_without_the_other_is_refused(tmp_path, capsys, monkeypatch):
    no_compute(monkeypatch)
    refused(["match", temple(1), temple(2), "--out", str(tmp_path / "m.png"), "--model", "pretrained",
             "--K0", "1500"], capsys, "--K0 given without --K1")


def test_a_mask_refused_after_an_exif_rotation_says_so(tmp_path, capsys, monkeypatch):
    no_compute(monkeypatch)
    photo = tmp_path / "turned.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6                                      # shown turned 90 deg: 480x640
    Image.open(temple(1)).convert("RGB").save(photo, exif=exif)
    mask = tmp_path / "mask.png"
    cv2.imwrite(str(mask), np.full((480, 640), 255, np.uint8))     # drawn on the stored 640x480 pixels
    refused(["match", str(photo), temple(2), "--out", str(tmp_path / "m.png"), "--model", "pretrained",
             "--mask0", str(mask)], capsys, "EXIF orientation")


def test_two_identical_images_say_zero_baseline(tmp_path, capsys):
    rc, out, _ = run_main(["match", temple(1), temple(1), "--out", str(tmp_path / "m.png"), "--model", "pretrained",
                           "--max-keypoints", "256", "--box0", *BOX, "--box1", *BOX, "--K0", *K, "--K1", *K], capsys)
    assert rc == 0 and "do not move between the images" in out and "zero baseline" in out


def test_a_non_utf8_pairs_file_is_named(tmp_path):
    path = tmp_path / "pairs.csv"
    path.write_bytes(b"image0,image1\n\xff\xfe\x00bad\n")
    with pytest.raises(ValueError, match=f"{path}: the pairs file is not UTF-8"):
        realdata.load_pairs_file(path)


def test_a_corrupt_results_json_is_named(tmp_path, capsys):
    (tmp_path / "results.json").write_text("[{\"table\": ")
    line = refused(["--results", "--output-dir", str(tmp_path)], capsys, "not valid JSON", nbrun.main)
    assert str(tmp_path / "results.json") in line


def test_a_negative_instance_is_refused_like_a_negative_seed(tmp_path, capsys):
    for option in ("--instance", "--seed"):
        refused(["render-pair", "--category", "shoe", option, "-1", "--out", str(tmp_path / "p.npz")], capsys,
                f"{option}: must lie in [0, 2**32), got -1")


def test_a_nan_in_results_json_is_refused_not_shown(tmp_path, capsys):
    record = {"table": "table1", "row": "x", "split": "shoe", "metric": "acc@5", "value": float("nan"),
              "ci_low": 68.8, "ci_high": 100.0, "scale": "smoke", "seed": 0}
    write_records(tmp_path, [record])
    refused(["--results", "--output-dir", str(tmp_path)], capsys, "non-finite or non-numeric value: nan", nbrun.main)
    assert not (tmp_path / "RESULTS.md").exists()


@pytest.mark.skipif(not Path("/proc/self").exists(), reason="needs /proc")
def test_an_unwritable_out_is_refused_before_the_compute(capsys, monkeypatch):
    """/proc takes no new file, whatever the permission bits say (root included)."""
    no_compute(monkeypatch)
    refused(["match", temple(1), temple(2), "--out", "/proc/lfm3d-m.png", "--model", "pretrained"], capsys,
            "cannot write in the folder /proc")


# ------------------------------------------------------------------ found by the probe round over these changes
def test_a_truncated_png_is_one_line_without_the_decoders_own(tmp_path):
    cut = tmp_path / "t.png"
    cut.write_bytes((T / "templeSR0001.png").read_bytes()[:50000])
    child = subprocess.run([sys.executable, "-m", "lfm3d", "match", str(cut), temple(2), "--out",
                            str(tmp_path / "m.png"), "--model", "pretrained"], cwd=ROOT, capture_output=True, text=True)
    err = child.stderr.strip().splitlines()
    assert child.returncode == 2 and len(err) == 1 and f"image {cut} is truncated or damaged" in err[0], err


def test_release_from_a_folder_that_is_no_run_and_a_negative_wall_time_are_one_line(tmp_path, capsys):
    refused(["--from", str(tmp_path), "--only", "nocs-shoe"], capsys, "not a training run's folder", release.main)
    (tmp_path / "artefact.json").write_text("{}")
    refused(["--from", str(tmp_path), "--only", "nocs-shoe", "--wall-s", "-5"], capsys,
            "--wall-s must be a positive number", release.main)


def test_nbrun_timeout_below_one_second_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(nbrun, "execute", lambda *a, **k: pytest.fail("a notebook ran"))
    refused(["--timeout", "-1", "--only", "01", "--output-dir", str(tmp_path)], capsys,
            "--timeout must be >= 1 second", nbrun.main)
