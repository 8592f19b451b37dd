"""The harness of the bad-input corpus (tests/test_hostile_*.py).

:func:`world` builds, once per test module, a small pristine workspace: a session ``s``
(task coaster + mug) holding a 2-episode dataset ``ds.zarr`` (40x32 cameras), a valid
template file, and its template draft in ``session.json``. Each case copies it, spoils one
thing, runs one command **in-process** (``kdil_studio.cli.main`` with argv, as the console
script does) and :func:`assert_refused` checks: exit status 2, exactly one line of stderr
starting with ``error:`` (``Error:`` for a usage error, whose usage lines come before it), no
traceback, and not one byte written or changed under the workspace (names, sizes and
sha256 of every file, before and after).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import shutil
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from _writer_proc import make_cameras, make_episode

ERROR_LINE = re.compile(r"^(error|Error): \S")


@dataclass(frozen=True)
class Outcome:
    code: int
    out: str
    err: str


def kdil(*args: str, cwd: Path | None = None) -> Outcome:
    """Run ``kdil-studio ARGS`` in this process (as the console script: ``cli.main``)."""
    from kdil_studio import cli

    out, err = io.StringIO(), io.StringIO()
    argv, here = sys.argv, os.getcwd()
    sys.argv = ["kdil-studio", *args]
    code = 0
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            cli.main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException:  # a bug: the console script would print this traceback
        err.write(traceback.format_exc())
        code = 1
    finally:
        sys.argv = argv
        os.chdir(here)
    return Outcome(code, out.getvalue(), err.getvalue())


def tree_digest(root: Path) -> dict[str, str]:
    """Relative path -> sha256 (``<dir>`` for folders, ``<fifo>`` for FIFOs) of everything under ``root``."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for d in dirnames:
            out[os.path.relpath(os.path.join(dirpath, d), root)] = "<dir>"
        for f in filenames:
            p = os.path.join(dirpath, f)
            rel = os.path.relpath(p, root)
            if not os.path.isfile(p) or os.path.islink(p):
                out[rel] = "<special>"
                continue
            with open(p, "rb") as fh:
                out[rel] = hashlib.sha256(fh.read()).hexdigest()
    return out


def assert_refused(outcome: Outcome, before: dict[str, str], root: Path, *needles: str) -> None:
    """The corpus's assertion (module docstring)."""
    text = outcome.out + outcome.err
    assert "Traceback" not in text, outcome.err[-3000:]
    assert outcome.code == 2, (outcome.code, outcome.out[-500:], outcome.err[-1500:])
    lines = [line for line in outcome.err.splitlines() if line.strip()]
    errors = [line for line in lines if ERROR_LINE.match(line)]
    assert len(errors) == 1, outcome.err
    if errors[0].startswith("error: "):
        assert lines == errors, outcome.err  # a KdilError: that one line and nothing else
    for needle in needles:
        assert needle in errors[0], errors[0]
    after = tree_digest(root)
    changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
    assert not changed, f"written or changed: {changed[:10]}"


def make_template_dict(dim: int = 16, k: int = 4, seed: int = 0) -> dict:
    """A valid knowledge template file's JSON (``k`` keypoints of ``dim`` features)."""
    from kdil_studio.data import synthetic

    rng = np.random.default_rng(seed)
    obj = synthetic.make_object(rng, n_points=500, dim=dim)
    return synthetic.make_template(obj, synthetic.keypoint_indices(obj, k, rng)).to_dict()


def build_world(root: Path) -> Path:
    """The pristine workspace of the module docstring under ``root``; returns ``root``."""
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.session.store import open_or_create
    from kdil_studio.session.task import Role, TaskSpec

    store = open_or_create("s", root / "sessions", task=TaskSpec("mug", (Role("coaster", True), Role("mug"))))
    cameras = make_cameras()
    ds = EpisodeDataset.create(root / "sessions" / "s" / "ds.zarr", cameras)
    for seed, length in ((0, 5), (1, 7)):
        ds.append(make_episode(cameras, seed, length))
    tpl = make_template_dict()
    (root / "mug.json").write_text(json.dumps(tpl))
    draft = {"name": "mug", "source": None, "backend": {"name": "kdil-dense", "dim": 16, "weights_hash": "0" * 64},
             "keypoints": [{"name": kp["name"], "position": kp["position"], "feature": kp["feature"],
                            "pixel": None, "camera": None, "point": None} for kp in tpl["keypoints"]]}
    store.update(lambda d: (d["datasets"].append("ds.zarr"), d["templates"].__setitem__("mug", draft),
                            d["current"].update(dataset="ds.zarr", object="mug")))
    return root


def fresh(pristine: Path, tmp: Path) -> Path:
    """A copy of the pristine workspace in ``tmp/w``."""
    dest = tmp / "w"
    shutil.copytree(pristine, dest, symlinks=True)
    return dest
