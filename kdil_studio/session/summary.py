"""``kdil-studio session show``: what a session holds, as a dict and as text."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from kdil_studio.errors import KdilError
from kdil_studio.session.session import Session
from kdil_studio.session.templates import file_hash, template_path


def session_summary(name: str, root: str | Path = Path("sessions")) -> dict[str, Any]:
    """``{"name", "folder", "task" (TaskSpec dict or None), "cloud", "split", "templates": {role:
    {"file", "name", "keypoints", "sha256"} | {"file": None}}, "datasets": [{"name", "episodes",
    "frames"}], "episodes": {"total", "training", "held_out"}, "runs": [names]}``."""
    sess = Session.open(name, root)
    task = sess.task
    templates: dict[str, Any] = {}
    for role in (task.role_names if task else []):
        path = template_path(sess.templates_dir, role)
        if path.is_file():
            from kdil_studio.template.model import KnowledgeTemplate

            try:
                t = KnowledgeTemplate.load(path)
                templates[role] = {"file": str(path.relative_to(sess.folder)), "name": t.name,
                                   "keypoints": len(t.keypoints), "sha256": file_hash(path)}
            except KdilError as exc:
                templates[role] = {"file": str(path.relative_to(sess.folder)), "error": str(exc)}
        else:
            templates[role] = {"file": None}
    datasets = []
    for rel in sess.dataset_names():
        ds = sess.dataset(rel)
        datasets.append({"name": rel, "episodes": len(ds), "frames": ds.num_frames})
    episodes = {"total": len(sess.episodes())}
    if task is not None:
        episodes.update(training=len(sess.training_episodes()), held_out=len(sess.held_out_episodes()))
    runs_dir = sess.folder / "runs"
    runs = sorted(p.parent.name for p in runs_dir.glob("*/run.json")) if runs_dir.is_dir() else []
    return {"name": sess.name, "folder": str(sess.folder), "task": None if task is None else task.to_dict(),
            "cloud": sess.data["cloud"], "split": sess.data["split"], "templates": templates, "datasets": datasets,
            "episodes": episodes, "runs": runs}


def describe_session(s: dict[str, Any]) -> str:
    """The summary as lines for people."""
    lines = [f"session {s['name']} ({s['folder']})"]
    task = s["task"]
    if task is None:
        lines.append("task: none declared (kdil-studio session new --roles ..., or train --task PRESET)")
    else:
        roles = ", ".join(r["name"] + (" (yaw-symmetric)" if r["yaw_symmetric"] else "") for r in task["roles"])
        lines.append(f"task: {task['name']}: {roles}; simulator: {task['simulator'] or 'none (offline evaluation)'}")
    ws = s["cloud"]["workspace"]
    lines.append(f"cloud: workspace {ws['lower']} .. {ws['upper']} m, voxel {1000 * s['cloud']['voxel']:g} mm, "
                 f"cameras {', '.join(s['cloud']['cameras']) or 'all'}, table {s['cloud']['table']}"
                 + (f", pixel stride {s['cloud']['pixel_stride']}" if "pixel_stride" in s["cloud"] else "")
                 + (f", features within {s['cloud']['feature_crop']} px of the objects"
                    if "feature_crop" in s["cloud"] else ""))
    for role, t in s["templates"].items():
        if t["file"] is None:
            lines.append(f"template {role}: none yet (annotate it in the studio)")
        elif "error" in t:
            lines.append(f"template {role}: {t['file']} is damaged: {t['error']}")
        else:
            lines.append(f"template {role}: {t['file']} {t['name']}, {t['keypoints']} keypoints, {t['sha256']}")
    for d in s["datasets"]:
        lines.append(f"dataset {d['name']}: {d['episodes']} episodes, {d['frames']} frames")
    e = s["episodes"]
    lines.append(f"episodes: {e['total']}" + (f", {e['training']} train, {e['held_out']} held out"
                                              if "training" in e else ""))
    if s["runs"]:
        lines.append(f"runs: {', '.join(s['runs'])}")
    return "\n".join(lines)
