"""The ``kdil-studio`` command line: parse, call the library, print.

Heavy modules are imported inside each command so that ``--help`` stays fast. Every
:class:`~kdil_studio.errors.KdilError` is printed as ``error: <message>`` and exits 2.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from kdil_studio.errors import KdilError

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="kdil-studio: knowledge templates, template matching and the simulated world of KDIL.",
)
template_app = typer.Typer(no_args_is_help=True, help="Inspect knowledge template files.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks that print tables and write JSON.")
app.add_typer(template_app, name="template")
sim_app = typer.Typer(no_args_is_help=True, help="The simulated world: tasks, instances, demonstrations.")
app.add_typer(bench_app, name="bench")
app.add_typer(sim_app, name="sim")
features_app = typer.Typer(no_args_is_help=True, help="Semantic feature backends.")
app.add_typer(features_app, name="features")
session_app = typer.Typer(no_args_is_help=True, help="Sessions: a task, its datasets, templates and runs.")
app.add_typer(session_app, name="session")
dataset_app = typer.Typer(no_args_is_help=True, help="Episode datasets (zarr stores).")
app.add_typer(dataset_app, name="dataset")
SEED_MAX = 2**31 - 1
"""Largest seed any command takes (numpy and torch seeds; episode i of a run uses seed + i)."""
ROOT_OPTION = typer.Option(Path("sessions"), "--root", help="Folder holding the sessions.")


def _writable_folder(path: Path | None) -> Path | None:
    """Option callback for an output path: refuse it before the work when its folder cannot be
    made or written (the nearest existing folder above it must be a writable folder; nothing is
    created here, so a refusal later leaves no folders behind)."""
    if path is None:
        return None
    import os

    parent = path.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise typer.BadParameter(f"cannot write {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise typer.BadParameter(f"cannot write {path}: {parent} is not writable")
    return path


def _writable_file(path: Path | None) -> Path | None:
    """Option callback for an output file: as :func:`_writable_folder`, and not a folder."""
    if path is not None and path.is_dir():
        raise typer.BadParameter(f"{path} is a folder; give a file path")
    return _writable_folder(path)


RAY_OPTION = typer.Option(False, "--ray", help="One Ray task per item on a local Ray instance (the [ray] extra).")
RAY_ADDRESS_OPTION = typer.Option(None, "--ray-address", help="Run the tasks on this Ray cluster (auto, or HOST:6379; "
                                                              "implies --ray; docs/scale.md).")
JSON_OPTION = typer.Option(None, "--json", callback=_writable_file, help="Write the results here as JSON.")
"""The ``--json PATH`` option of every benchmark (checked writable before the work)."""


def _write_json(path: Path | None, obj: object) -> None:
    if path is not None:
        from kdil_studio.io import atomic_write_json

        atomic_write_json(path, obj)
        typer.echo(f"wrote {path}")


@template_app.command("validate")
def template_validate(file: Path) -> None:
    """Check a template file; exit 2 with the first wrong field."""
    from kdil_studio.template.model import KnowledgeTemplate

    template = KnowledgeTemplate.load(file)
    typer.echo(f"ok: {file} ({template.category}, {len(template.keypoints)} keypoints, {template.backend.name})")


@template_app.command("show")
def template_show(file: Path) -> None:
    """Print a template's keypoints, backend and provenance."""
    from kdil_studio.template.model import KnowledgeTemplate, describe

    typer.echo(describe(KnowledgeTemplate.load(file)))


@template_app.command("part")
def template_part(
    file: Path = typer.Argument(..., help="The template file, rewritten in place."),
    part: str = typer.Argument(..., help="Part name (e.g. rim), or - for no part."),
    keypoints: list[str] = typer.Argument(..., help="Names of the keypoints to put in the part."),
) -> None:
    """Put keypoints in a part: parts keep the template's rotation in fine matching but scale and
    move on their own (a mug's rim and handle); a part of one keypoint acts as none."""
    from kdil_studio.template.model import KnowledgeTemplate

    template = KnowledgeTemplate.load(file).with_part(None if part == "-" else part, keypoints)
    template.save(file)
    parts = template.parts
    shown = "; ".join(f"{name}: {', '.join(template.names[i] for i in idx)}" for name, idx in parts.items())
    typer.echo(f"wrote {file} (parts: {shown or 'none'})")


@template_app.command("drop-surface")
def template_drop_surface(file: Path = typer.Argument(..., help="The template file, rewritten in place.")) -> None:
    """Remove a template's surface, so that fine matching refines keypoint by keypoint again: for a
    template meant for other instances of its category, whose shapes its object's surface is not."""
    from kdil_studio.template.model import KnowledgeTemplate

    template = KnowledgeTemplate.load(file)
    if template.surface is None:
        typer.echo(f"{file} has no surface; left as it was")
        return
    template.with_surface(None).save(file)
    typer.echo(f"wrote {file} (surface of {len(template.surface)} points removed)")


@app.command("train")
def train_cmd(
    session: str = typer.Argument(..., help="Session name (folder sessions/<name>/)."),
    task: str = typer.Option(None, help="The session's task; a session that declares none (made by an older "
                                        "kdil-studio) gets this simulator preset: mug, tool or drawer."),
    obs: str = typer.Option("fine", help="Keypoint source: fine, coarse, top1 or oracle."),
    steps: int = typer.Option(1000, min=1, max=10**7, help="Total optimizer steps."),
    device: str = typer.Option("cpu", help="cpu or cuda: where matching's feature extractor and training run."),
    seed: int = typer.Option(0, min=0, max=SEED_MAX, help="Training seed."),
    demos: int = typer.Option(None, min=1, max=10**6,
                              help="Train on the first N training demonstrations only (default: all)."),
    tiny: bool = typer.Option(False, help="The small smoke-test network (down dims 32,64; seconds per run)."),
    resume: bool = typer.Option(False, help="Continue the run from its last checkpoint."),
    run: str = typer.Option(None, help="Run name (default <task>_<obs>_s<seed>)."),
    templates: Path = typer.Option(None, help="Folder of <role>.json templates (default: the session's templates/)."),
    root: Path = ROOT_OPTION,
    ray: bool = RAY_OPTION,
    ray_address: str = RAY_ADDRESS_OPTION,
) -> None:
    """Match the templates on every demonstration's first frame (cached), then train the policy.

    Data-parallel over N GPUs (or N CPU processes): torchrun --nproc_per_node N -m -- kdil_studio.cli train ..."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from kdil_studio.errors import InputError
    from kdil_studio.fanout import ray_spec
    from kdil_studio.policy.config import tiny_config
    from kdil_studio.policy.distributed import current as data_parallel
    from kdil_studio.policy.evaluate import describe_heldout
    from kdil_studio.policy.fitcheck import describe_fit, latest_fit
    from kdil_studio.policy.train_session import train_session
    from kdil_studio.session.session import Session
    from kdil_studio.policy.run import read_metrics

    sess = Session.open(session, root)
    if sess.task is None:
        if task is None:
            sess.require_task()  # the one-line refusal naming what to do
        from kdil_studio.sim.presets import apply_preset

        for line in apply_preset(sess, task):
            typer.echo(line)
    elif task is not None and task != sess.task.name:
        raise InputError(f"session {session} declares task {sess.task.name!r}, not {task!r}")
    if run is not None:
        from kdil_studio.session.task import check_name

        check_name(run, "run name")
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[loss]}"), TimeRemainingColumn())
    dp = data_parallel()
    with Progress(*columns, disable=dp is not None and not dp.main) as progress:
        bars: dict[str, int] = {}

        def on_progress(stage: str, done: int, total: int, info: dict) -> None:
            if stage not in bars:
                label = "matching first frames" if stage == "match" else f"training ({obs})"
                bars[stage] = progress.add_task(label, total=total, loss="")
            loss = f"loss {info['loss']:.4f}" if "loss" in info else ""
            progress.update(bars[stage], completed=done, total=total, loss=loss)

        run_dir = train_session(session, obs=obs, steps=steps, device=device, seed=seed, resume=resume,
                                root=root, progress=on_progress, run=run, max_demos=demos,
                                config=tiny_config() if tiny else None, templates_dir=templates,
                                ray=ray_spec(ray, ray_address), echo=progress.console.print)
    if dp is not None and not dp.main:
        return
    typer.echo(f"run: {run_dir}")
    rows = read_metrics(run_dir / "metrics.jsonl")
    fit = latest_fit(rows)
    if fit is not None:
        typer.echo(describe_fit(fit))
    held = next((r for r in reversed(rows) if "heldout_pos_mm" in r), None)
    if held is not None:
        typer.echo(describe_heldout(held))


@app.command("rollout")
def rollout_cmd(
    run: Path = typer.Argument(..., help="Run directory sessions/<name>/runs/<run>/."),
    episodes: int = typer.Option(20, min=1, max=10**5, help="Number of evaluation episodes."),
    instances: str = typer.Option("seen", help="seen, unseen (cycled) or one instance name."),
    seed: int = typer.Option(0, min=0, max=SEED_MAX, help="Seed of the first episode (episode i uses seed + i)."),
    device: str = typer.Option("cpu", help="cpu or cuda (feature extraction)."),
    record: bool = typer.Option(True, help="Record every episode to sessions/<name>/rollouts/<run>/*.rrd."),
    record_every: int = typer.Option(None, min=1, max=10**6,
                                     help="Recorded images every N steps (default: at every re-plan)."),
    time_limit: int = typer.Option(None, min=1, max=10**7,
                                   help="Max control steps per episode (default 1.5 x the mean demo length)."),
    allow_changed_matching: bool = typer.Option(
        False, help="Execute a run trained on keypoints of other templates or another matching version."),
    runtime: str = typer.Option("torch", help="Action chunks in eager torch, or onnx (ONNX Runtime, the [onnx] extra)."),
    rematch_every: int = typer.Option(None, help="Closed loop: re-match the keypoints every N control steps."),
    remote: str = typer.Option(None, help="Drive the world through a policy server (ws://127.0.0.1:8765); "
                                          "it observes and plans, nothing is recorded."),
    token: str = typer.Option(None, envvar="KDIL_POLICY_TOKEN",
                              help="The policy server's shared secret (--remote; or $KDIL_POLICY_TOKEN)."),
    ray: bool = RAY_OPTION,
    ray_address: str = RAY_ADDRESS_OPTION,
    compare_serial: bool = typer.Option(False, help="With --ray: run the episodes serially first (its recordings are "
                                                    "then replaced by the Ray run's) and print the speed-up."),
) -> None:
    """Execute a trained policy (open loop, or closed loop with --rematch-every) and print a summary table."""
    import contextlib

    from rich.progress import Progress

    from kdil_studio.errors import InputError
    from kdil_studio.fanout import ray_spec
    from kdil_studio.sim.rollouts import describe_speed, rollout_result_path, rollout_run, summary_table

    spec = ray_spec(ray, ray_address)
    if compare_serial and spec is None:
        raise InputError("--compare-serial compares a --ray run with a serial one; add --ray")
    client = None
    if remote is not None:
        from kdil_studio.deploy.client import PolicyClient

        if rematch_every is not None or runtime != "torch":
            raise InputError("with --remote, --rematch-every and --runtime are the server's (kdil-studio serve-policy)")
        if spec is not None:
            raise InputError("--remote drives one policy server; it does not run on Ray")
        client, record = PolicyClient(remote, token=token), False
        rematch_every = client.hello["rematch_every"]
    with Progress() as progress, (client or contextlib.nullcontext()):
        def bar(label: str):
            bars: list[int] = []  # drawn from the first call, once the run has been checked and loaded

            def on_progress(stage: str, done: int, total: int, row: dict) -> None:
                if not bars:
                    bars.append(progress.add_task(f"{label} ({instances})", total=total))
                progress.update(bars[0], completed=done)
            return on_progress

        kw = dict(episodes=episodes, instances=instances, seed=seed, device=device, record=record,
                  record_every=record_every, time_limit=time_limit, allow_changed_matching=allow_changed_matching,
                  runtime=runtime, echo=progress.console.print, rematch_every=None if client else rematch_every,
                  remote=client)
        serial = rollout_run(run, write=False, progress=bar("serial rollouts"), **kw) if compare_serial else None
        result = rollout_run(run, ray=spec, progress=bar("rollouts"), **kw)
    typer.echo(summary_table(result))
    typer.echo(describe_speed(result, serial))
    typer.echo(f"wrote {rollout_result_path(run, instances, seed, rematch_every)}")
    if record:
        typer.echo(f"recordings: {Path(run).parent.parent / 'rollouts' / Path(run).name}/ "
                   f"(kdil-studio replay {Path(run).parent.parent.name} --episode N)")


@app.command("serve-policy")
def serve_policy_cmd(
    run: Path = typer.Argument(..., help="Run directory sessions/<name>/runs/<run>/."),
    host: str = typer.Option("127.0.0.1", help="Address to bind; anything but localhost warns."),
    port: int = typer.Option(8765, min=1, max=65535, help="Port."),
    rematch_every: int = typer.Option(None, help="Closed loop: re-match from the frames infer carries every N steps."),
    runtime: str = typer.Option("torch", help="Action chunks in eager torch, or onnx (ONNX Runtime)."),
    token: str = typer.Option(None, envvar="KDIL_POLICY_TOKEN",
                              help="Shared secret every client's hello must carry (or $KDIL_POLICY_TOKEN, "
                                   "which process lists do not show)."),
    device: str = typer.Option("cpu", help="cpu or cuda (feature extraction)."),
    allow_changed_matching: bool = typer.Option(False, help="Serve a run trained with another matching version."),
) -> None:
    """Serve a trained run to a robot's control loop: WebSocket + msgpack (docs/deploy.md)."""
    from kdil_studio.deploy.server import serve_policy

    serve_policy(run, host=host, port=port, rematch_every=rematch_every, runtime=runtime, token=token, device=device,
                 echo=typer.echo, allow_changed_matching=allow_changed_matching)


@app.command("replay")
def replay_cmd(
    target: str = typer.Argument(..., help="A .rrd file, or a session name (its rollout recordings)."),
    episode: int = typer.Option(None, min=0, max=10**9, help="Episode of the session's rollouts (or dataset with --demo); default 0."),
    demo: bool = typer.Option(False, help="Record a dataset episode of the session on the fly."),
    web: bool = typer.Option(False, help="Serve the web viewer on 127.0.0.1 (also used without a display)."),
    save: Path = typer.Option(None, help="Write the recording to this .rrd and open no viewer."),
    run: str = typer.Option(None, help="Rollout run of the session (default: the one recorded last)."),
    dataset: str = typer.Option(None, help="Dataset of the session for --demo (default: its first)."),
    image_every: int = typer.Option(1, min=1, max=10**6, help="--demo: images every N steps."),
    port: int = typer.Option(9090, min=1, max=65535, help="Web viewer port."),
    root: Path = typer.Option(Path("sessions"), help="Folder holding the sessions."),
    device: str = typer.Option("cpu", help="cpu or cuda (--demo's first-frame matching)."),
) -> None:
    """Open a demonstration or rollout in Rerun's viewer (native, or web on 127.0.0.1)."""
    from kdil_studio.replay.commands import replay

    replay(target, episode=episode, demo=demo, web=web, save=save, run=run, dataset=dataset,
           image_every=image_every, port=port, root=root, device=device, echo=typer.echo)


@app.command("demo")
def demo(seed: int = typer.Option(0, min=0, max=SEED_MAX, help="Seed of the generated scenes.")) -> None:
    """Build the demo session (when missing), then match a template on generated scenes."""
    from kdil_studio.demo import ensure_demo_session, run_demo

    sess = ensure_demo_session(Path("sessions"), echo=typer.echo)
    for name in sess.dataset_names():
        typer.echo(f"dataset: {sess.folder / name}")
    run_demo(seed=seed, out_dir=sess.folder, echo=typer.echo)


@features_app.command("train")
def features_train(
    out: Path = typer.Option(..., callback=_writable_file,
                           help="Weights file to write (a .sha256 file is written beside it)."),
    seed: int = typer.Option(
        None, min=0, max=SEED_MAX, help="Seed of the rendered data and the training (default: the shipped weights' seed, TrainConfig.seed)."),
    minutes: float = typer.Option(
        None, min=0.01, max=10**5, help="Optional wall-clock cap; a capped run stops early, and its weights then differ from the seed's."),
    same_part_targets: bool = typer.Option(
        False, help="Targets on the query's own part only (TrainConfig.same_part_targets; not the shipped weights)."),
    raycast_fraction: float = typer.Option(
        0.25, min=0.0, max=1.0,
        help="Share of scenes ray-cast in a random appearance (TrainConfig.raycast_fraction; the shipped weights' 0.25)."),
    normals: bool = typer.Option(
        True, help="Surface normals from depth as input channels (TrainConfig.normals; on for the shipped weights)."),
) -> None:
    """Train kdil-dense on renders of freshly randomised instances (reproduces the shipped weights)."""
    from kdil_studio.sim.feature_train import TrainConfig, train

    train(out, seed=seed, minutes=minutes, progress=typer.echo,  # its last line: "wrote OUT (hash)"
          config=TrainConfig(same_part_targets=same_part_targets, raycast_fraction=raycast_fraction,
                             normals=normals))


@features_app.command("list")
def features_list() -> None:
    """The feature backends the registry knows."""
    from kdil_studio.features.registry import DEFAULT, available

    for name in available():
        typer.echo(f"{name}{' (default)' if name == DEFAULT else ''}")


@bench_app.command("matching")
def bench_matching(
    json_path: Path = JSON_OPTION,
    quick: bool = typer.Option(False, help="6 scenes per category, 6 poses per scan."),
    features: str = typer.Option("kdil-dense", "--features", help="Feature backend."),
    weights: Path = typer.Option(None, "--weights", help="Backend weights (default: shipped)."),
    scenes: int = typer.Option(None, min=1, help="Scenes per category (default 100, quick 6)."),
    renderer: str = typer.Option("mujoco", help="Scan renderings: mujoco (textured, untextured), raycast "
                                 "(flat, lambert, untextured) or all."),
    scans_only: bool = typer.Option(False, help="Only the real-scan rows (no simulated categories)."),
    scan_poses: int = typer.Option(None, min=2, help="Poses per scan (default 31, quick 6; pose 0 makes the template)."),
    ray: bool = RAY_OPTION,
    ray_address: str = RAY_ADDRESS_OPTION,
) -> None:
    """Matching accuracy on unseen instances and real scans (paper Table IV): error cm, <3 cm rate, ms."""
    from kdil_studio.bench.matching_accuracy import CATEGORIES, format_table, run
    from kdil_studio.fanout import ray_spec

    result = run(quick=quick, backend=features, weights=weights, n_scenes=scenes, renderer=renderer,
                 categories=() if scans_only else CATEGORIES, scan_poses=scan_poses, echo=typer.echo,
                 ray=ray_spec(ray, ray_address))
    typer.echo(format_table(result))
    _write_json(json_path, result)


@bench_app.command("scan-labels")
def bench_scan_labels() -> None:
    """Label the shipped templates' keypoints on the scanned mugs and tools (geometry rules) and store them."""
    from kdil_studio.bench.scan_labels import LABELS_PATH, write_labels
    from kdil_studio.bench.scans import labelled_surfaces

    labels = write_labels(labelled_surfaces())
    typer.echo(f"wrote {LABELS_PATH} ({len(labels['scans'])} scans)")


@template_app.command("build-shipped")
def template_build_shipped(
    out: Path = typer.Option(None, help="Folder of the template files (default: the package's kdil_studio/templates/)."),
    features: str = typer.Option("kdil-dense", "--features", help="Feature backend."),
    weights: Path = typer.Option(None, "--weights", help="Backend weights (default: shipped)."),
    seed: int = typer.Option(0, min=0, max=SEED_MAX, help="Reset seed of the seen instances' scenes."),
) -> None:
    """Build the shipped templates <object>.json for every task object on the seen instances."""
    from kdil_studio.bench.shipped_templates import build_shipped_templates

    for info in build_shipped_templates(out, backend=features, weights=weights, seed=seed).values():
        typer.echo(f"{info['path']}: {info['kind']} ({len(info['keypoints'])} keypoints)")


@bench_app.command("matching-speed")
def bench_matching_speed(
    json_path: Path = JSON_OPTION,
    quick: bool = typer.Option(False, help="A small grid for CI."),
    repeats: int = typer.Option(7, min=1, help="Timed repeats per case (median reported)."),
) -> None:
    """Median ms and error (mm) of top1 / coarse / fine vs open3d's RANSAC."""
    from kdil_studio.bench.matching_speed import format_table, run

    result = run(quick=quick, repeats=repeats)
    typer.echo(format_table(result))
    _write_json(json_path, result)


@app.command("import")
def import_cmd(
    fmt: str = typer.Argument(..., metavar="FORMAT", help="lerobot, knowledgeil, rosbag or folder."),
    source: Path = typer.Argument(..., help="The recording: a dataset folder, a bag, a folder of frames."),
    session: str = typer.Option(..., help="Session to import into: <root>/<session>/ (created when missing)."),
    calibration: Path = typer.Option(None, help="Calibration YAML: K, size, T_base_cam, depth_scale per camera."),
    cameras: str = typer.Option(None, help="Comma-separated cameras to import (default: all)."),
    roles: str = typer.Option(None, help="Comma-separated object roles recorded as each episode's objects (a new "
                                         "session gets them as its task; default: the session's task)."),
    dataset: str = typer.Option(None, help="Writes <root>/<session>/<dataset>.zarr (default: the source's name)."),
    mapping: Path = typer.Option(None, help="Mapping YAML (lerobot: state/action/camera keys; rosbag: topics)."),
    quat: str = typer.Option(None, help="Quaternion order of recorded poses: xyzw or wxyz (default: the format's)."),
    tolerance: float = typer.Option(0.02, min=0.0, help="Largest gap between associated messages, seconds."),
    fps: float = typer.Option(30.0, min=0.001, help="Frame rate of a folder whose frames are numbered (timestamps)."),
    gripper_scale: float = typer.Option(None, help="Metres of gripper width per recorded unit (default: the format's)."),
    root: Path = ROOT_OPTION,
) -> None:
    """Import recordings into a session's dataset: appends, resumable, atomic per episode."""
    import re
    import shutil

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from kdil_studio.data.importers import ImportOptions, plan_import
    from kdil_studio.data.importers.writer import write_episodes
    from kdil_studio.errors import InputError
    from kdil_studio.session.format import FILE_NAME
    from kdil_studio.session.store import LOCK_NAME, SessionStore, open_or_create, session_folder
    from kdil_studio.session.task import Role, TaskSpec, check_name

    folder = session_folder(session, root)
    existed, had_session = folder.exists(), (folder / FILE_NAME).is_file()
    task = SessionStore(folder).data["task"] if had_session else None
    wanted = tuple(r.strip() for r in roles.split(",") if r.strip()) if roles else ()
    if task is not None and wanted and list(wanted) != [r["name"] for r in task["roles"]]:
        raise InputError(f"--roles {','.join(wanted)} differ from session {session}'s task roles "
                         f"{','.join(r['name'] for r in task['roles'])}")
    objects = wanted or (tuple(r["name"] for r in task["roles"]) if task is not None else ())
    spec = TaskSpec(objects[-1], tuple(Role(r) for r in objects)) if wanted and task is None else None
    base = source.resolve()
    name = dataset or re.sub(r"[^A-Za-z0-9_.-]", "_", base.stem if base.is_file() else base.name).lstrip("_.-")
    check_name(name or fmt, "--dataset")
    options = ImportOptions(calibration=calibration, objects=objects, quat=quat, mapping=mapping,
                            tolerance=tolerance, fps=fps, gripper_scale=gripper_scale,
                            cameras=tuple(c.strip() for c in cameras.split(",") if c.strip()) if cameras else ())
    sources = plan_import(fmt, source, options)
    open_or_create(session, root, task=spec)
    try:
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("frames"),
                      TimeRemainingColumn()) as progress:
            bar = progress.add_task(f"importing {fmt}", total=None)
            summary = write_episodes(sources, folder / f"{name or fmt}.zarr",
                                     lambda done, total, _desc: progress.update(bar, completed=done, total=total))
    except KdilError:  # the writer took its episodes back; the session it made goes too
        if not existed:
            shutil.rmtree(folder, ignore_errors=True)
        elif not had_session:
            for made in (FILE_NAME, LOCK_NAME):
                (folder / made).unlink(missing_ok=True)
        raise
    typer.echo(f"imported {summary.imported} episodes ({summary.frames} frames) into {summary.dataset}"
               + (f"; {summary.skipped} already there" if summary.skipped else "")
               + f"; it holds {summary.episodes}")


@dataset_app.command("verify")
def dataset_verify(path: Path = typer.Argument(..., help="A dataset folder (<name>.zarr).")) -> None:
    """Check every chunk of a dataset is present and decodes, and the counts agree with episode_ends."""
    from rich.progress import Progress

    from kdil_studio.data.verify import verify_dataset
    from kdil_studio.errors import FormatError

    with Progress(transient=True) as progress:
        bar = progress.add_task("verifying", total=None)
        report = verify_dataset(path, progress=lambda done, total: progress.update(bar, completed=done, total=total))
    for problem in report.problems[1:]:
        typer.echo(problem, err=True)
    if not report.ok:
        raise FormatError(report.summary())
    typer.echo(f"ok: {path} ({report.episodes} episodes, {report.frames} frames, {report.chunks} chunks)")


@app.command("serve")
def serve_cmd(
    session: str = typer.Argument("demo", help="Session name: sessions/<name>/ (created when missing)."),
    host: str = typer.Option("127.0.0.1", help="Address to bind; anything but localhost warns (no authentication)."),
    port: int = typer.Option(8080, min=0, max=65535, help="Port (refused when busy; 0: any free port)."),
    root: Path = typer.Option(Path("sessions"), help="Folder holding the sessions."),
    allow_origin: list[str] = typer.Option([], help="An origin (http://host:port) whose pages may also connect; "
                                                    "repeatable (default: only the studio's own address)."),
    ray: bool = RAY_OPTION,
    ray_address: str = RAY_ADDRESS_OPTION,
) -> None:
    """Serve the studio (viser) on a session; every change is saved to session.json."""
    from kdil_studio.fanout import ray_spec
    from kdil_studio.studio.app import serve

    serve(session, host=host, port=port, root=root, block=True, allow_origins=tuple(allow_origin),
          ray=ray_spec(ray, ray_address))


@app.command("export-template")
def export_template_cmd(
    session: str,
    name: str = typer.Option(..., help="Template name or object role (mug, coaster, tool, holder, drawer)."),
    out: Path = typer.Option(None, help="Folder (writes <template name>.json inside) or a .json path "
                                        "(default: the session's templates/exports/)."),
    root: Path = ROOT_OPTION,
) -> None:
    """Write a copy of a session's template as a validated template file."""
    from kdil_studio.studio.app import export_template

    typer.echo(f"wrote {export_template(session, name, out, root=root)}")


@session_app.command("new")
def session_new(
    name: str = typer.Argument(..., help="Session name: the folder <root>/<name>/ (created)."),
    preset: str = typer.Option(None, help="A simulated task: mug, tool or drawer (roles, cloud, held-out split)."),
    roles: str = typer.Option(None, help="Comma-separated object roles in observation order, e.g. coaster,mug."),
    yaw_symmetric: str = typer.Option("", help="Comma-separated roles that look the same turned about the vertical."),
    task: str = typer.Option(None, help="Task name (default: the last role)."),
    workspace: str = typer.Option(None, help="Crop box x0,y0,z0,x1,y1,z1 in metres, robot base frame."),
    voxel: float = typer.Option(None, min=1e-4, max=0.1, help="Voxel edge of the cloud, metres (default 0.004)."),
    cameras: str = typer.Option(None, help="Comma-separated cameras fused into the cloud (default: all)."),
    pixel_stride: int = typer.Option(None, min=1, max=8, help="Lift every n-th pixel of every n-th row (default 1: "
                                     "all; 2 lifts a quarter, docs/deploy.md)."),
    feature_crop: int = typer.Option(None, min=0, max=1024, help="Matching extracts features only around the object "
                                     "pixels, this margin in pixels (default: the whole image; docs/deploy.md)."),
    root: Path = ROOT_OPTION,
) -> None:
    """Create a session that declares its task (a simulator preset, or your own object roles)."""
    from kdil_studio.errors import InputError
    from kdil_studio.session.format import FILE_NAME
    from kdil_studio.session.store import session_folder
    from kdil_studio.session.task import Role, TaskSpec

    if (preset is None) == (roles is None):
        raise InputError("give either --preset mug|tool|drawer or --roles a,b[,...]")
    if (session_folder(name, root) / FILE_NAME).exists():
        raise InputError(f"session {session_folder(name, root)} already exists")
    if preset is not None:
        if yaw_symmetric or task:
            raise InputError("--yaw-symmetric and --task come with --roles; a preset sets them")
        from kdil_studio.sim.presets import create_preset_session

        sess = create_preset_session(name, preset, root)
        options = (workspace, voxel, cameras, pixel_stride, feature_crop)
        if any(o is not None for o in options):
            sess.store.update(lambda d: d.__setitem__("cloud", _cloud_option(d["cloud"], *options)))
    else:
        from kdil_studio.session.format import DEFAULT_CLOUD
        from kdil_studio.session.store import open_or_create

        names = [r.strip() for r in roles.split(",") if r.strip()]
        symmetric = [r.strip() for r in yaw_symmetric.split(",") if r.strip()]
        unknown = [r for r in symmetric if r not in names]
        if unknown:
            raise InputError(f"--yaw-symmetric names {unknown}, which are not among --roles {names}")
        spec = TaskSpec(task or (names[-1] if names else ""), tuple(Role(r, r in symmetric) for r in names))
        from kdil_studio.geometry.scene import CloudConfig

        cloud = CloudConfig.from_dict(_cloud_option(DEFAULT_CLOUD, workspace, voxel, cameras, pixel_stride,
                                                    feature_crop), where="--workspace")
        open_or_create(name, root, task=spec, cloud=cloud)
    typer.echo(f"created {session_folder(name, root)}")
    _show_session(name, root, as_json=False)


def _cloud_option(cloud: dict, workspace: str | None, voxel: float | None, cameras: str | None,
                  pixel_stride: int | None = None, feature_crop: int | None = None) -> dict:
    """``cloud`` (a CloudConfig dict) with the ``session new`` options applied."""
    from kdil_studio.errors import InputError

    out = {**cloud, "workspace": dict(cloud["workspace"])}
    if workspace is not None:
        try:
            v = [float(x) for x in workspace.split(",")]
        except ValueError:
            raise InputError(f"--workspace must be 6 numbers x0,y0,z0,x1,y1,z1, got {workspace!r}") from None
        if len(v) != 6:
            raise InputError(f"--workspace must be 6 numbers x0,y0,z0,x1,y1,z1, got {len(v)}")
        out["workspace"] = {"lower": v[:3], "upper": v[3:]}
    if voxel is not None:
        out["voxel"] = voxel
    if cameras is not None:
        out["cameras"] = [c.strip() for c in cameras.split(",") if c.strip()]
    if pixel_stride is not None:
        out["pixel_stride"] = pixel_stride
    if feature_crop is not None:
        out["feature_crop"] = feature_crop
    return out


@session_app.command("show")
def session_show(
    name: str = typer.Argument(..., help="Session name."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of text."),
    root: Path = ROOT_OPTION,
) -> None:
    """A session's task, templates (with sha256), datasets and episodes."""
    _show_session(name, root, as_json)


def _show_session(name: str, root: Path, as_json: bool) -> None:
    import json

    from kdil_studio.session.summary import describe_session, session_summary

    summary = session_summary(name, root)
    typer.echo(json.dumps(summary, indent=2) if as_json else describe_session(summary))


@bench_app.command("studio")
def bench_studio(
    json_path: Path = JSON_OPTION,
    session: str = typer.Option("demo", help="Session whose dataset is used (never modified)."),
    dataset: str = typer.Option(None, help="Dataset of the session (default: its first)."),
    repeats: int = typer.Option(10, min=1, help="Timed repeats (median reported)."),
    weights: Path = typer.Option(None, help="kdil-dense weights (default: the shipped ones)."),
) -> None:
    """Server-side latencies: click -> marker, heatmap repaint (100k points), frame switch."""
    from kdil_studio.bench.studio import format_table, run

    result = run(session=session, repeats=repeats, weights=weights, dataset=dataset)
    typer.echo(format_table(result))
    _write_json(json_path, result)


@sim_app.command("list")
def sim_list() -> None:
    """Tasks and their seen / unseen object instances."""
    from kdil_studio.sim.objects.registry import TASKS, list_instances

    for task in TASKS:
        split = list_instances(task)
        typer.echo(f"{task}: seen {', '.join(split['seen'])}; unseen {', '.join(split['unseen'])}")


@sim_app.command("generate")
def sim_generate(
    task: str = typer.Option(..., help="mug, tool or drawer."),
    episodes: int = typer.Option(..., help="Number of demonstrations (1-100000)."),
    instances: str = typer.Option("seen", help="seen, unseen (cycled) or one instance name."),
    seed: int = typer.Option(0, min=0, max=SEED_MAX, help="Seed of the first episode (episode i uses seed + i)."),
    out: Path = typer.Option(None, callback=_writable_folder, help="Dataset path (a .zarr folder)."),
    session: str = typer.Option(None, help="Write <task>_<instances>.zarr into this session instead (created with "
                                           "the task's preset when missing; appends)."),
    root: Path = ROOT_OPTION,
    depth_noise: bool = typer.Option(True, help="Apply the depth noise model."),
    append: bool = typer.Option(False, help="Add to an existing dataset."),
) -> None:
    """Record scripted expert demonstrations with both cameras into a zarr dataset."""
    from rich.progress import Progress

    from kdil_studio.errors import InputError
    from kdil_studio.sim.generate import episode_plan, generate

    if (out is None) == (session is None):
        raise InputError("give either --out PATH.zarr or --session NAME")
    plan = episode_plan(task, instances, episodes, seed)
    if session is not None:
        from kdil_studio.sim.presets import create_preset_session

        out = create_preset_session(session, task, root).folder / f"{task}_{instances}.zarr"
        append = True
    with Progress() as progress:
        bar = progress.add_task(f"{task} demonstrations", total=len(plan))
        summary = generate(
            task, episodes, instances, seed, out, depth_noise=depth_noise, append=append,
            on_episode=lambda i, ep: progress.update(bar, advance=1),
        )
    ok = sum(row["success"] for row in summary)
    typer.echo(f"wrote {len(summary)} episodes to {out} ({ok} successful)")


@sim_app.command("render")
def sim_render(
    task: str = typer.Option(..., help="mug, tool or drawer."),
    instance: str = typer.Option(None, help="Instance name (default: the seen one)."),
    seed: int = typer.Option(0, min=0, max=SEED_MAX, help="Seed of the initial state."),
    out: Path = typer.Option(Path("frame.png"), callback=_writable_file, help="PNG to write (front | side)."),
) -> None:
    """Render the front and side cameras of a freshly reset world to one PNG."""
    import cv2

    from kdil_studio.errors import InputError
    from kdil_studio.io import atomic_write_bytes
    from kdil_studio.sim.generate import render_preview

    if out.suffix.lower() != ".png":
        raise InputError(f"--out must end in .png, got {out}")
    ok, png = cv2.imencode(".png", render_preview(task, instance, seed)[..., ::-1])
    atomic_write_bytes(out, png.tobytes())
    typer.echo(f"wrote {out}")


@bench_app.command("import")
def bench_import(
    json_path: Path = JSON_OPTION,
    frames: int = typer.Option(60, min=2, help="Frames of the made folder."),
    repeats: int = typer.Option(3, min=1, help="Timed imports (median reported)."),
    source: Path = typer.Option(None, help="Time this folder source instead of a made one."),
    workers: int = typer.Option(2, min=1, help="Decoding threads."),
) -> None:
    """Frames per second of a folder import (640x480 PNG RGB-D, features excluded); goal >= 30 per camera."""
    from kdil_studio.bench.import_speed import format_table, run

    result = run(frames=frames, repeats=repeats, source=source, workers=workers)
    typer.echo(format_table(result))
    _write_json(json_path, result)


@bench_app.command("features")
def bench_features(
    json_path: Path = JSON_OPTION,
    repeats: int = typer.Option(10, min=1, help="Timed repeats (median reported)."),
    threads: int = typer.Option(None, min=1, help="torch threads (default: torch's)."),
) -> None:
    """Median ms per frame: kdil-dense at 640x480 vs a ViT-S/14 (DINOv2's cost) at 448x448."""
    from kdil_studio.bench.features_speed import format_table, run

    result = run(repeats=repeats, threads=threads)
    typer.echo(format_table(result))
    _write_json(json_path, result)


@bench_app.command("policy")
def bench_policy(
    json_path: Path = JSON_OPTION,
    quick: bool = typer.Option(False, help="The small CI configuration (mug, 3 demos, tiny network)."),
    tasks: str = typer.Option(None, help="Comma-separated tasks (default mug,tool,drawer)."),
    obs: str = typer.Option(None, help="Comma-separated observation sources (default oracle,top1,fine)."),
    steps: int = typer.Option(None, min=1, max=10**7, help="Optimizer steps per policy (default 3000)."),
    down_dims: str = typer.Option(None, help="U-Net widths, e.g. 64,128 (default the paper's 256,512)."),
    lr: float = typer.Option(None, help="Peak learning rate (default Diffusion Policy's 1e-4)."),
    seen_trials: int = typer.Option(None, min=1, max=10**5, help="Rollouts on the seen instance (default 20)."),
    unseen_trials: int = typer.Option(None, min=1, max=10**5, help="Rollouts on unseen instances (default 10)."),
    efficiency: bool = typer.Option(True, help="Also the mug data-efficiency runs (12, 24, 45 demos)."),
    augment: bool = typer.Option(True, help="The paper's spatial augmentation (+-0.2 m, +-30 deg) in training."),
    ema: bool = typer.Option(False, help="Roll out an exponential moving average of the weights (decay 0.999)."),
    seed: int = typer.Option(None, min=0, max=SEED_MAX, help="Training seed of every run (default 0); runs are named ..._s<seed>."),
    root: Path = typer.Option(Path("sessions"), help="Folder holding the bench session."),
    session: str = typer.Option(None, help="Bench session name (default bench-policy, or bench-policy-quick)."),
    ray: bool = RAY_OPTION,
    ray_address: str = RAY_ADDRESS_OPTION,
    compare_serial: bool = typer.Option(False, help="Run fresh rollouts serially first too, for the speed-up."),
) -> None:
    """Success per task, observation source and split, shaped like the paper's Tables I and II."""
    from kdil_studio.bench.policy import format_tables, make_config, run
    from kdil_studio.fanout import ray_spec

    cfg = make_config(quick, tasks, steps, down_dims, seen_trials, unseen_trials, efficiency, lr, obs, augment, ema,
                      seed)
    result = run(cfg, root=root, session=session or ("bench-policy-quick" if quick else "bench-policy"), echo=typer.echo,
                 ray=ray_spec(ray, ray_address), compare_serial=compare_serial)
    typer.echo(format_tables(result))
    _write_json(json_path, result)


@bench_app.command("latency")
def bench_latency(
    run: Path = typer.Argument(..., help="A run folder (sessions/<name>/runs/<run>/) or its checkpoint."),
    json_path: Path = JSON_OPTION,
    repeats: int = typer.Option(60, min=1, max=10**5, help="Timed chunks (the median is reported)."),
    threads: int = typer.Option(1, min=1, max=1024, help="torch / ONNX Runtime threads for the measurement."),
    runtime: str = typer.Option("torch,onnx", help="Comma-separated runtimes to time in turns: torch, onnx."),
    frames: int = typer.Option(10, min=0, help="Also frame in -> chunk out over N simulated frames, with and "
                                               "without the tracking prior (0: the chunk alone)."),
) -> None:
    """Median ms of one DDIM action chunk of a trained run alone (goal <= 30 ms on CPU), and of
    frame in -> chunk out with tracking (goal <= 100 ms), per stage."""
    from kdil_studio.bench.host import torch_threads
    from kdil_studio.bench.policy import format_latency, latency

    names = [r.strip() for r in runtime.split(",") if r.strip()]
    result = latency(run, repeats=repeats, threads=threads, runtimes=names, echo=typer.echo)
    typer.echo(format_latency(result))
    if frames:
        from kdil_studio.bench.frame_latency import format_frame_latency, frame_latency

        with torch_threads(threads):  # the fastest chunk runtime asked for: ONNX when listed
            result["frame"] = frame_latency(run, repeats=frames, runtime="onnx" if "onnx" in names else names[0])
        typer.echo(format_frame_latency(result["frame"]))
    _write_json(json_path, result)


@bench_app.command("closed-loop")
def bench_closed_loop(
    json_path: Path = JSON_OPTION,
    quick: bool = typer.Option(False, help="The CI configuration: the mug, a tiny policy, 2 episodes per row."),
    tasks: str = typer.Option(None, help="Comma-separated tasks (default mug,tool)."),
    trials: int = typer.Option(None, min=1, help="Episodes per row (default 20, quick 2)."),
    runs: str = typer.Option(None, help="Runs to evaluate, task=PATH comma-separated (default: bench policy's fine runs)."),
    rematch_every: int = typer.Option(8, min=1, help="Closed loop's re-match period, control steps."),
    time_limit: int = typer.Option(None, min=1, help="Max control steps per episode (default 1.5 x the mean demo)."),
    root: Path = typer.Option(Path("sessions"), help="Folder holding the bench policy sessions."),
    ray: bool = RAY_OPTION,
    ray_address: str = RAY_ADDRESS_OPTION,
) -> None:
    """Open vs closed loop, with and without a push of the object after the first chunk (goal: closed >= 17/20)."""
    import dataclasses

    from kdil_studio.bench.closed_loop import ClosedLoopConfig, format_table, quick_config, run
    from kdil_studio.errors import InputError
    from kdil_studio.fanout import ray_spec

    cfg = quick_config() if quick else ClosedLoopConfig()
    changes: dict = {"rematch_every": rematch_every}
    if tasks is not None:
        changes["tasks"] = tuple(t.strip() for t in tasks.split(",") if t.strip())
        if not changes["tasks"] or any(t not in ("mug", "tool") for t in changes["tasks"]):
            raise InputError(f"--tasks must name mug and/or tool, got {tasks!r}")
    if runs is not None:
        pairs = [p.split("=", 1) for p in runs.split(",") if p.strip()]
        if any(len(p) != 2 for p in pairs):
            raise InputError(f"--runs must be task=PATH pairs, comma-separated, got {runs!r}")
        changes["runs"] = {t.strip(): v.strip() for t, v in pairs}
    for name, value in (("trials", trials), ("time_limit", time_limit)):
        if value is not None:
            changes[name] = value
    result = run(dataclasses.replace(cfg, **changes), root=root, echo=typer.echo, ray=ray_spec(ray, ray_address))
    typer.echo(format_table(result))
    _write_json(json_path, result)


@bench_app.command("sim")
def bench_sim(
    json_path: Path = JSON_OPTION,
    seeds: int = typer.Option(50, min=1, help="Expert seeds per instance."),
    repeats: int = typer.Option(3, min=1, help="Rendered episodes timed (median reported)."),
) -> None:
    """Seconds per rendered demonstration, physics × real time, expert success."""
    from kdil_studio.bench.sim import format_table, run

    result = run(n_seeds=seeds, repeats=repeats, echo=typer.echo)
    typer.echo(format_table(result))
    _write_json(json_path, result)


def main() -> None:
    """Console entry point: run the app, turning KdilError into a one-line error."""
    try:
        app(standalone_mode=False)
    except KdilError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except OSError as exc:  # the machine's, not the input's: a full disk, no permission, a file size limit
        import logging
        import warnings

        from kdil_studio.errors import os_error_message

        typer.echo(f"error: {os_error_message(exc)}", err=True)
        # The aborted work's pending writes (zarr's asyncio tasks) fail again as the interpreter
        # exits; the error above is the report, their echoes are not.
        sys.unraisablehook = lambda _unraisable: None
        logging.getLogger("asyncio").setLevel(logging.CRITICAL)
        warnings.simplefilter("ignore")  # "coroutine ... was never awaited"
        sys.exit(2)
    except typer.Abort:
        typer.echo("aborted", err=True)
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.TyperException as exc:  # usage errors: typer >= 0.26 raises its vendored click's here
        exc.show()  # usage line, hint and "Error: ..."
        sys.exit(exc.exit_code)


if __name__ == "__main__":
    main()
