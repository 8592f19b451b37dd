"""The command line: bad input gives one line `error: ...` and exit 2; good input works."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kdil_studio.data import synthetic
from kdil_studio.template.model import KnowledgeTemplate


def kdil(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "kdil_studio.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


@pytest.fixture(scope="module")
def template_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    obj = synthetic.make_object(rng, n_points=2000, dim=64)
    path = tmp_path_factory.mktemp("templates") / "mug.json"
    synthetic.make_template(obj, synthetic.keypoint_indices(obj, 6, rng)).save(path)
    return path


def assert_one_line_error(result: subprocess.CompletedProcess, *needles: str) -> None:
    assert result.returncode == 2, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    for needle in needles:
        assert needle in lines[0]


def test_template_validate_and_show(template_file: Path) -> None:
    ok = kdil("template", "validate", str(template_file))
    assert ok.returncode == 0 and "6 keypoints" in ok.stdout
    shown = kdil("template", "show", str(template_file))
    assert shown.returncode == 0
    template = KnowledgeTemplate.load(template_file)
    for name in template.names:
        assert name in shown.stdout


def test_template_part_groups_keypoints_and_refuses_bad_parts(template_file: Path, tmp_path: Path) -> None:
    path = tmp_path / "mug.json"
    path.write_bytes(template_file.read_bytes())
    names = KnowledgeTemplate.load(path).names
    done = kdil("template", "part", str(path), "rim", *names[:3])
    assert done.returncode == 0 and f"parts: rim: {', '.join(names[:3])}" in done.stdout
    assert [kp.part for kp in KnowledgeTemplate.load(path).keypoints] == ["rim"] * 3 + [None] * (len(names) - 3)
    assert f"{names[0]}" in kdil("template", "show", str(path)).stdout and "part rim" in kdil(
        "template", "show", str(path)).stdout
    before = path.read_bytes()
    assert_one_line_error(kdil("template", "part", str(path), "a/b", names[3], names[4]), "part", "a/b")
    assert_one_line_error(kdil("template", "part", str(path), "rim", names[3], "nope"), "no keypoint nope")
    assert path.read_bytes() == before
    cleared = kdil("template", "part", str(path), "-", *names[:3])
    assert cleared.returncode == 0 and "parts: none" in cleared.stdout
    assert path.read_bytes() == template_file.read_bytes()


def test_template_drop_surface_removes_only_the_surface(template_file: Path, tmp_path: Path) -> None:
    path = tmp_path / "mug.json"
    plain = KnowledgeTemplate.load(template_file)
    surface = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32) * 0.03
    plain.with_surface(surface).save(path)
    assert "surface  50 points" in kdil("template", "show", str(path)).stdout
    done = kdil("template", "drop-surface", str(path))
    assert done.returncode == 0 and "surface of 50 points removed" in done.stdout
    assert KnowledgeTemplate.load(path) == plain and KnowledgeTemplate.load(path).surface is None
    again = kdil("template", "drop-surface", str(path))
    assert again.returncode == 0 and "has no surface" in again.stdout
    assert KnowledgeTemplate.load(path) == plain
    assert_one_line_error(kdil("template", "drop-surface", str(tmp_path / "missing.json")), "does not exist")


def test_template_validate_names_the_wrong_field(template_file: Path, tmp_path: Path) -> None:
    data = json.loads(template_file.read_text())
    data["keypoints"][2]["feature"] = data["keypoints"][2]["feature"][:5]
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps(data))
    assert_one_line_error(kdil("template", "validate", str(broken)), "keypoints[2].feature")
    assert_one_line_error(kdil("template", "validate", str(tmp_path / "missing.json")), "does not exist")
    (tmp_path / "junk.json").write_text("{not json")
    assert_one_line_error(kdil("template", "show", str(tmp_path / "junk.json")), "junk.json")
    assert_one_line_error(kdil("template", "show", str(tmp_path)), "is a folder")
    assert_one_line_error(kdil("serve", "s", "--root", str(tmp_path / "junk.json")), "cannot create the session folder")


def test_sim_commands_reject_bad_input(tmp_path: Path) -> None:
    listed = kdil("sim", "list")
    assert listed.returncode == 0 and "mug: seen mug_classic" in listed.stdout
    out = str(tmp_path / "x.zarr")
    assert_one_line_error(kdil("sim", "generate", "--task", "cup", "--episodes", "1", "--out", out), "unknown task")
    assert_one_line_error(
        kdil("sim", "generate", "--task", "mug", "--episodes", "1", "--instances", "tool_fork_blue", "--out", out),
        "does not belong to task 'mug'",
    )
    assert_one_line_error(kdil("sim", "generate", "--task", "mug", "--episodes", "0", "--out", out), "--episodes")
    assert not Path(out).exists()


def test_sim_render_writes_a_png(tmp_path: Path) -> None:
    out = tmp_path / "frame.png"
    result = kdil("sim", "render", "--task", "drawer", "--out", str(out))
    assert result.returncode == 0, result.stderr
    import cv2

    image = cv2.imread(str(out))
    assert image.shape == (480, 1280, 3)
    assert image.std() > 10  # a rendered scene, not a blank frame
    assert_one_line_error(kdil("sim", "render", "--task", "drawer", "--out", str(tmp_path / "f.jpg")), ".png")


def assert_usage_error(result: subprocess.CompletedProcess, *needles: str) -> None:
    assert result.returncode == 2, result
    assert "Traceback" not in result.stderr + result.stdout, result.stderr
    error = [line for line in result.stderr.splitlines() if line.startswith("Error: ")]
    assert len(error) == 1, result.stderr
    for needle in needles:
        assert needle in error[0]


def test_usage_errors_are_one_line_before_any_work(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert_usage_error(kdil("export-template", str(tmp_path)), "Missing option '--name'")
    assert_usage_error(kdil("bench", "features", "--repeats", "abc"), "--repeats")
    assert_usage_error(kdil("bench", "features", "--repeats", "0"), "--repeats", "greater than or equal to 1")
    assert_usage_error(kdil("bench", "sim", "--seeds", "0"), "--seeds")
    assert_usage_error(kdil("serve", "demo", "--port", "70000", "--root", str(tmp_path)), "--port")
    assert_usage_error(kdil("--bogus"), "No such option")
    assert_usage_error(kdil("bench", "nope"), "No such command")
    # an output that cannot be written is refused at once, not after the work
    assert_usage_error(kdil("bench", "features", "--json", str(blocker / "out.json")), "--json", "cannot write")
    assert_usage_error(kdil("bench", "features", "--json", str(tmp_path)), "--json", "is a folder")
    assert_usage_error(kdil("features", "train", "--out", str(blocker / "w.pt")), "--out", "cannot write")
    assert_usage_error(kdil("sim", "generate", "--task", "mug", "--episodes", "1", "--out", str(blocker / "d.zarr")),
                       "--out", "cannot write")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]
