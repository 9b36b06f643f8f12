"""The notebooks of notebooks/ (jupytext percent scripts) run top to bottom as plain scripts, from another working
directory, and write the pictures and print the numbers they promise."""

import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from PIL import Image

pytestmark = [pytest.mark.slow, pytest.mark.render]
NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def run_notebook(name: str, tmp_path: Path) -> tuple[str, Path]:
    """Runs ``notebooks/<name>.py`` from an empty folder with its outputs in a tmp folder -> (stdout, out dir)."""
    cwd, out = tmp_path / "cwd", tmp_path / "out"
    cwd.mkdir()
    env = {**os.environ, "SCEMOS_NOTEBOOK_OUT": str(out), "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)  # as a user runs it: one CPU device, not the test session's four
    t = time.perf_counter()
    res = subprocess.run([sys.executable, str(NOTEBOOKS / f"{name}.py")], cwd=cwd, env=env, capture_output=True,
                         text=True, timeout=900)  # fmt: skip
    seconds = time.perf_counter() - t
    assert res.returncode == 0, f"{name} failed ({res.returncode}):\n{res.stderr[-3000:]}"
    print(f"{name}: {seconds:.1f} s")
    assert not list(cwd.iterdir()), "the notebook wrote into the working directory"
    return res.stdout, out


def number(stdout: str, pattern: str) -> float:
    """The number captured by ``pattern`` (one group) on a line of ``stdout``; fails naming the pattern."""
    m = re.search(pattern, stdout, re.MULTILINE)
    assert m, f"no line matching {pattern!r} in:\n{stdout[-3000:]}"
    value = float(m.group(1))
    assert math.isfinite(value), m.group(0)
    return value


def image(path: Path) -> Image.Image:
    assert path.is_file(), path
    with Image.open(path) as im:
        im.verify()  # a readable, complete file
    im = Image.open(path)
    assert min(im.size) >= 32, (path, im.size)
    return im


def test_world_and_scene_cues(tmp_path):
    stdout, out = run_notebook("01_world_and_scene_cues", tmp_path)
    assert image(out / "bev.png").size == (288, 288)
    top = image(out / "top_view_heightmaps.png")
    assert top.size[0] > top.size[1]  # the tiles beside the top view
    assert [image(out / f"heightmap_{k}.png").size for k in range(4)] == [(32, 32)] * 4
    assert number(stdout, r"^raster cell: ([\d.]+) m$") == pytest.approx(0.02)
    assert number(stdout, r"^walking \(walk\) heightmap under the pelvis: ([-\d.]+) m$") == pytest.approx(0, abs=0.01)
    seat = number(stdout, r"^seated \(sit_idle\) heightmap under the pelvis: ([-\d.]+) m$")
    assert 0.25 < seat < 0.8  # a seat, above the floor
    assert re.search(r"NumPy and JAX samplers differ by at most [\d.e-]+ m", stdout)
    assert "train" in stdout and "windows" in stdout  # the data info table


def test_tokenizer(tmp_path):
    stdout, out = run_notebook("02_tokenizer", tmp_path)
    image(out / "reconstruction.png")
    tokens = re.search(r"^token ids: \[([\d, ]+)\]$", stdout, re.MULTILINE)
    assert tokens, stdout[-3000:]
    ids = [int(v) for v in tokens.group(1).split(",")]
    assert len(ids) == 20 and all(0 <= i < 32 for i in ids)
    assert 0.0 < number(stdout, r"^codebook usage: ([\d.]+)$") <= 1.0
    assert (out / "tokenizer" / "eval_test.json").is_file()
    assert "| ours |" in stdout  # the markdown row of `scemos eval tokenizer`


def test_generation(tmp_path):
    stdout, out = run_notebook("03_generation", tmp_path)
    gen = out / "generated"
    assert (gen / "motion.npz").is_file() and (gen / "motion.bvh").read_text().startswith("HIERARCHY")
    gif = image(gen / "motion.gif")
    assert gif.format == "GIF" and gif.n_frames > 1
    image(gen / "top_view.png")
    assert number(stdout, r"^end distance to \w+: ([\d.]+) m$") >= 0.0
    assert number(stdout, r"^frames: (\d+) ") == 144  # two segments: 80 + 80 - 16 overlapping frames
    assert re.search(r"^timings \(s\): \{'render': [\d.]+, 'encoders'", stdout, re.MULTILINE)
