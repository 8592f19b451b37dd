"""A training run folder ``sessions/<name>/runs/<run>/``: self-contained and reproducible.

- ``run.json`` (:func:`read_run_info`): ``{"format": "kdil-run", "version": 2, "session",
  "task" (:class:`~kdil_studio.session.task.TaskSpec`), "obs", "roles", "device",
  "templates": {"<role>": "sha256:<hex of the file bytes>"}, "matching_version", "cloud"
  (:class:`~kdil_studio.geometry.scene.CloudConfig`), "backend": {"name", "weights"},
  "episodes": [{"dataset", "episode"}], "held_out": [...]}``;
- ``templates/<role>.json``: copies of the templates the run observed with (their hashes
  are the ones in ``run.json``; :func:`run_observer` checks them);
- ``matches.json``: every trained-on and held-out episode's first-frame matches
  (:class:`~kdil_studio.matching.pipeline.MatchResult` per role), what the Inspect tab shows;
- ``config.json``, ``metrics.jsonl``, ``checkpoints/latest.pt`` (and ``checkpoints/eval.json``),
  ``normalizer.json``: written by :func:`kdil_studio.policy.train.train` and the train command.

Execution (rollouts, the policy server) observes with the run's own templates, cloud and
backend, so it sees keypoints made like those it was trained on; a run trained with another
matching version than this code's is refused unless asked for.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from kdil_studio.errors import FormatError, InputError, NotFoundError
from kdil_studio.geometry.scene import CloudConfig
from kdil_studio.io import read_json
from kdil_studio.matching.pipeline import VERSION as MATCHING_VERSION
from kdil_studio.policy.config import OBS_SOURCES
from kdil_studio.policy.observe import Observer, make_extractor
from kdil_studio.session.task import TaskSpec
from kdil_studio.session.templates import file_hash, template_path

RUN_FORMAT = "kdil-run"
RUN_VERSION = 2
"""2: the run holds its task, templates (copies and hashes), cloud and backend."""
RUN_KEYS = ("task", "obs", "roles", "templates", "matching_version", "cloud", "backend", "episodes")
"""Fields of ``run.json`` that every reader of a run needs."""
TEMPLATES = "templates"
"""The run's copies of its templates."""


def default_run_name(task: str, obs: str, seed: int) -> str:
    return f"{task}_{obs}_s{seed}"


def read_run_info(run_dir: str | Path) -> dict[str, Any]:
    """The ``run.json`` of a training run, checked (module docstring).

    Raises:
        NotFoundError: ``run_dir`` holds no ``run.json`` (not a training run).
        FormatError: it is damaged, from before version 2, or names an unknown obs source.
    """
    run_json = Path(run_dir) / "run.json"
    if not run_json.is_file():
        raise NotFoundError(f"{run_dir} is not a training run (no run.json)")
    info = read_json(run_json, "run file")
    if not isinstance(info, dict):
        raise FormatError(f"{run_json}: expected a JSON object, got {type(info).__name__}")
    if info.get("format") != RUN_FORMAT or info.get("version") != RUN_VERSION:
        raise FormatError(f"{run_json}: a run from before runs kept their own templates (version "
                          f"{info.get('version', 1)}, need {RUN_VERSION}); train it again")
    missing = [k for k in RUN_KEYS if k not in info]
    if missing:
        raise FormatError(f"{run_json}: missing {', '.join(missing)}; the run is damaged, train it again")
    if info["obs"] not in OBS_SOURCES:
        raise FormatError(f"{run_json}: obs {info['obs']!r} is not one of {', '.join(OBS_SOURCES)}; train the run again")
    task = TaskSpec.from_dict(info["task"], where=f"{run_json}: task")
    if info["roles"] != task.role_names:
        raise FormatError(f"{run_json}: roles {info['roles']!r} are not the task's {task.role_names}; train it again")
    CloudConfig.from_dict(info["cloud"], where=f"{run_json}: cloud")
    return info


def copy_templates(templates_dir: str | Path, roles: list[str], run_dir: str | Path) -> dict[str, str]:
    """Copy the roles' template files into ``run_dir/templates/``; returns role -> sha256 of the copies."""
    out = {}
    for role in roles:
        dst = template_path(Path(run_dir) / TEMPLATES, role)
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp = dst.with_name(f".{dst.name}.tmp")
        shutil.copyfile(template_path(templates_dir, role), tmp)
        tmp.replace(dst)
        out[role] = file_hash(dst)
    return out


def matching_change(info: dict[str, Any]) -> str | None:
    """None when the run's keypoints came from this code's matching version; else a phrase."""
    if info["obs"] == "oracle" or info["matching_version"] == MATCHING_VERSION:
        return None
    return f"it was trained on keypoints of matching v{info['matching_version']}, this code matches with v{MATCHING_VERSION}"


def run_observer(run_dir: str | Path, device: str = "cpu", source: str | None = None,
                 allow_changed_matching: bool = False) -> Observer:
    """The observer a run executes with: its own templates, cloud and backend (``source``
    defaults to the run's; ``"fine"`` for an oracle run's recordings needs its templates).

    Raises:
        FormatError: a template copy is missing or its hash is not the one ``run.json`` records.
        InputError: the run's matching version is not this code's (unless ``allow_changed_matching``).
    """
    run_dir = Path(run_dir)
    info = read_run_info(run_dir)
    source = source or info["obs"]
    change = None if allow_changed_matching else matching_change(info)
    if change is not None:
        raise InputError(f"{run_dir}: {change}; retrain the run, or pass --allow-changed-matching to execute it anyway")
    roles = info["roles"]
    if source == "oracle":
        return Observer(roles, "oracle")
    tdir = run_dir / TEMPLATES
    for role in roles:
        path = template_path(tdir, role)
        want = info["templates"].get(role)
        if want is None or not path.is_file() or file_hash(path) != want:
            raise FormatError(f"{run_dir}: the run's {role} template is missing or changed ({path}); train it again")
    extractor = make_extractor(info["backend"], device=device)
    return Observer.create(roles, source, tdir, CloudConfig.from_dict(info["cloud"]), extractor)


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The complete lines of a ``metrics.jsonl`` (a line still being written is left out); [] when missing."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return []
    lines = text.split("\n")[:-1]  # the part after the last newline is not a whole line yet
    return [json.loads(line) for line in lines if line.strip()]
