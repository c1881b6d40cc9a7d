"""The scripts in examples/ run as a user would run them (small sizes).

Scripts that rig run twice: in-process with ``o3dskin.rig.rig`` replaced by the ground truth (fast, tests
the script's own wiring), and as a real process with the real ``rig()`` (slow).
"""
from __future__ import annotations

import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import o3dskin.rig

from _gt import gt_rig

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def run_process(name, *args, cwd, timeout=600):
    p = subprocess.run([sys.executable, str(EXAMPLES / name), *map(str, args)], cwd=cwd, capture_output=True,
                       text=True, timeout=timeout)
    assert p.returncode == 0, f"{name} failed:\n{p.stdout}\n{p.stderr}"
    return p.stdout


def run_inprocess(name, *args, monkeypatch, cwd, capsys):
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", [str(EXAMPLES / name), *map(str, args)])
    code = 0
    try:
        runpy.run_path(str(EXAMPLES / name), run_name="__main__")
    except SystemExit as e:
        code = e.code or 0
    out = capsys.readouterr().out
    assert code == 0, out
    return out


@pytest.fixture
def gt_rigs(monkeypatch):
    """``rig()`` answering with the ground truth of registered synth cases (looked up by point count)."""
    table = {}

    def fake(target, template=None, **kw):
        from o3dskin.geometry import as_shape

        n = as_shape(target).n_points
        assert n in table, f"no ground truth for a target of {n} points"
        return table[n]

    monkeypatch.setattr(o3dskin.rig, "rig", fake, raising=False)
    return table


def test_every_example_is_tested():
    tested = {"rig_a_scan.py", "play_bvh_in_viewer.py", "export_gltf.py", "batch_folder.py", "evaluate.py"}
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested


def test_export_gltf(tmp_path):
    from o3dskin.animate import load_rig

    out = run_process("export_gltf.py", "--fps", "15", "--frames", "1:60", "-o", "w.glb", cwd=tmp_path)
    assert "13380 vertices" in out and "53 bones" in out
    r = load_rig(tmp_path / "w.glb")
    assert r.info["animations"] and r.n_points == 13380


def test_play_bvh_in_viewer_screenshot(tmp_path):
    from PIL import Image

    out = run_process("play_bvh_in_viewer.py", "--bone", "thigh_l", "--screenshot", "shot.png", cwd=tmp_path)
    assert "wrote shot.png" in out
    a = np.asarray(Image.open(tmp_path / "shot.png").convert("RGB")).astype(int)
    assert a.shape == (480, 640, 3) and a.std() > 5
    # the thigh's weights are drawn in the colour map's top colour (yellow), the rest stays dark
    yellow = (a[..., 0] > 180) & (a[..., 1] > 180) & (a[..., 2] < 100)
    assert yellow.sum() > 50


def test_rig_a_scan_wiring(tmp_path, monkeypatch, capsys, gt_rigs):
    r, _ = gt_rig(1, 0, "cloud", style="relaxed", n_points=3000)
    gt_rigs[r.n_points] = r
    out = run_inprocess("rig_a_scan.py", "--points", "3000", "--out", "o", monkeypatch=monkeypatch, cwd=tmp_path,
                        capsys=capsys)
    assert "rigged 3000 points with 53 bones" in out
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [
        "synthetic_scan_rig.glb", "synthetic_scan_rig.npz", "synthetic_scan_walk.glb"]


def test_batch_folder_wiring(tmp_path, monkeypatch, capsys, gt_rigs):
    from o3dskin.synth import _write_ply

    src = tmp_path / "in"
    src.mkdir()
    for i, (kind, kw) in enumerate((("cloud", dict(n_points=1500)), ("same", {}))):
        r, case = gt_rig(0, i, kind, **kw)
        gt_rigs[r.n_points] = r
        _write_ply(src / f"t{i}.ply", case.points, case.faces)
    (src / "broken.ply").write_text("not a ply file")
    (src / "notes.txt").write_text("ignored")
    code = 0
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["batch_folder.py", "in", "out"])
    try:
        runpy.run_path(str(EXAMPLES / "batch_folder.py"), run_name="__main__")
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr().out
    assert code == 2, out  # one file failed
    assert "| t0.ply | 1500 | cloud |" in out and "| t1.ply | 13380 | mesh |" in out and "broken.ply" in out
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["t0_rig.npz", "t0_walk.glb", "t1_rig.npz",
                                                                   "t1_walk.glb"]


def test_evaluate_wiring(tmp_path, monkeypatch, capsys, gt_rigs):
    for i in range(2):
        r, _ = gt_rig(0, i, "cloud", n_points=1200 + i)
        gt_rigs[r.n_points] = r
    gen_case = __import__("o3dskin.synth", fromlist=["Generator"]).Generator.case

    def case(self, index=0, **kw):  # the script asks for --points; make each case's count distinct
        kw["n_points"] = 1200 + index
        return gen_case(self, index, **kw)

    monkeypatch.setattr("o3dskin.synth.Generator.case", case)
    out = run_inprocess("evaluate.py", "--n", "2", "--points", "1200", monkeypatch=monkeypatch, cwd=tmp_path,
                        capsys=capsys)
    rows = [l for l in out.splitlines() if l.startswith("| 0 |") or l.startswith("| 1 |")]
    assert len(rows) == 2
    assert all("| 0.0 / 0.0 | 0.0 | 0.000 |" in row for row in rows), out  # ground truth: no error


@pytest.mark.slow
@pytest.mark.parametrize("name,args", [
    ("rig_a_scan.py", ("--points", "8000", "--out", "o")),
    ("evaluate.py", ("--n", "1", "--points", "8000")),
])
def test_rigging_examples_with_the_real_rig(tmp_path, name, args):
    if not callable(getattr(o3dskin.rig, "rig", None)):
        pytest.fail("o3dskin.rig.rig() does not exist yet")
    out = run_process(name, *args, cwd=tmp_path)
    assert out.strip()


def test_images_the_docs_show_exist():
    """Every image a document of the repository shows (``![...](path)``) is in the repository."""
    import re

    root = Path(__file__).resolve().parent.parent
    docs = [root / "README.md", *sorted((root / "docs").glob("*.md"))]
    missing = [f"{d.name}: {m}" for d in docs
               for m in re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", d.read_text())
               if not m.startswith("http") and not (d.parent / m).exists()]
    assert not missing, missing
