"""The Train and Rollout tabs: background jobs of a :class:`~kdil_studio.studio.jobs.JobManager`.

Drawing only: every button calls a :class:`JobManager` method; :meth:`JobPanels.refresh`
(called about once a second by the server) redraws the shown job from the files on disk.
All handles live on the server-level GUI, so a reloaded browser sees the same panels,
and a restarted server shows the newest job again (and follows it while it runs).
"""

from __future__ import annotations

import shlex
import socket
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.policy.fitcheck import describe_fit
from kdil_studio.policy.onnx_chunk import RUNTIMES
from kdil_studio.studio.jobs import Job, JobManager, TrainProgress

NONE = "-"
_EMPTY = (np.zeros(1), np.full(1, np.nan))
"""What an empty uPlot chart is given (see :meth:`TrainPanel._build_outputs`)."""
"""Dropdown value meaning "nothing to choose yet"."""


def _devices() -> tuple[str, ...]:
    import torch

    return ("cpu", "cuda") if torch.cuda.is_available() else ("cpu",)


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.0f} min" if seconds < 5400 else \
        f"{seconds / 3600:.1f} h"


class _JobPanel:
    """What both tabs share: a job chooser (newest first), a progress bar, a status line."""

    kind = ""

    def __init__(self, gui: Any, manager: JobManager, guard: Callable) -> None:
        self.manager = manager
        self._lock = threading.RLock()
        self._build_inputs(gui, guard)
        self.job_choice = gui.add_dropdown("Job", [NONE], initial_value=NONE)
        self.progress = gui.add_progress_bar(0.0)
        self.status = gui.add_markdown("")
        self._build_outputs(gui, guard)
        self.job_choice.on_update(guard(lambda e: self.draw()))
        self._ids: list[str] = []
        self.refresh()

    def _build_inputs(self, gui: Any, guard: Callable) -> None:
        raise NotImplementedError

    def _build_outputs(self, gui: Any, guard: Callable) -> None:
        raise NotImplementedError

    def _draw_job(self, job: Job) -> None:
        raise NotImplementedError

    def _draw_empty(self) -> None:
        raise NotImplementedError

    def shown(self) -> Job | None:
        """The job the chooser shows (None when the session has none of this kind)."""
        value = self.job_choice.value
        return None if value == NONE else self.manager.job(value.split(" ")[0])

    def show(self, job: Job) -> None:
        """List the jobs again and show ``job``."""
        with self._lock:
            self.refresh()
            self.job_choice.value = self._label(job)

    def refresh(self) -> None:
        """List this kind's jobs (a new one appears in the chooser), then redraw the shown one."""
        with self._lock:
            jobs = self.manager.jobs(self.kind)[::-1]
            ids = [j.id for j in jobs]
            if ids != self._ids:
                self._ids = ids
                self.job_choice.options = [self._label(j) for j in jobs] or [NONE]
            self.draw()

    def draw(self) -> None:
        with self._lock:
            job = self.shown()
            if job is None:
                self.progress.value, self.progress.animated = 0.0, False
                self._draw_empty()
            else:
                self.progress.animated = job.status == "running"
                self._draw_job(job)

    def _stop(self) -> None:
        job = self.shown()
        if job is None:
            raise InputError(f"there is no {self.kind} job to stop")
        self.manager.stop(job.id)
        self.refresh()

    @staticmethod
    def _label(job: Job) -> str:
        return f"{job.id} ({job.run})"

    def _failure(self, job: Job) -> str:
        code = "" if job.returncode is None else f" (exit status {job.returncode})"
        why = self.manager.log_tail(job)
        return f"{code}: `{why}`; full log in `{job.log}`" if why else f"{code}; log in `{job.log}`"


class TrainPanel(_JobPanel):
    """Observation source, steps, seed → ``kdil-studio train`` on the session's task; what the run
    will train on (templates with their hashes, episodes), progress bar, loss and offline-evaluation plots."""

    kind = "train"
    FIRST_CHUNK_HINT = ("First chunk: the error of the t = 0 action chunk on the demonstrations, where only the "
                        "keypoints tell the policy where to go (mm of TCP position, degrees of rotation); it shows "
                        "whether the policy reads the keypoints, which the loss does not.")

    def __init__(self, gui: Any, manager: JobManager, guard: Callable, studio: Any) -> None:
        self.studio = studio
        super().__init__(gui, manager, guard)

    def _build_inputs(self, gui: Any, guard: Callable) -> None:
        from kdil_studio.policy.config import OBS_SOURCES

        self.plan = gui.add_markdown("")
        self.obs = gui.add_dropdown("Observation", OBS_SOURCES, initial_value=OBS_SOURCES[0])
        self.steps = gui.add_number("Steps", 1000, min=1, max=10_000_000, step=1)
        self.seed = gui.add_number("Seed", 0, min=0, max=2**31 - 1, step=1)
        self.device = gui.add_dropdown("Device", _devices(), initial_value="cpu")
        self.resume = gui.add_checkbox("Resume the run's checkpoint", initial_value=False)
        self.tiny = gui.add_checkbox("Small smoke-test network", initial_value=False,
                                     hint="kdil-studio train --tiny: down dims 32,64, seconds per run; not for results")
        self.start_button = gui.add_button("Start training")
        self.stop_button = gui.add_button("Stop training")
        self.start_button.on_click(guard(lambda e: self.start()))
        self.stop_button.on_click(guard(lambda e: self._stop()))
        self.obs.on_update(guard(lambda e: self.describe_plan()))

    def _build_outputs(self, gui: Any, guard: Callable) -> None:
        # viser's uPlot keeps a chart's x range relative to its data; an empty first dataset would make
        # that NaN and the chart would stay blank until a reload, so "no data" is one point at x = 0 with no y.
        self.plot = gui.add_uplot(
            _EMPTY, ({"label": "step"}, {"label": "loss", "stroke": "#1e90ff", "width": 2}),
            title="Training loss", scales={"x": {"time": False}, "y": {"distr": 3, "log": 10}}, aspect=1.6)
        self.eval_plot = gui.add_uplot(
            (*_EMPTY, _EMPTY[1]), ({"label": "step"}, {"label": "held-out mm", "stroke": "#e8590c", "width": 2},
                     {"label": "first chunk mm", "stroke": "#2b8a3e", "width": 2}),
            title="Offline evaluation (held-out demonstrations, TCP position error)",
            scales={"x": {"time": False}}, aspect=1.6, visible=False)
        self.first_chunk = gui.add_markdown("", visible=False)
        self._plotted = -1
        self.describe_plan()

    def describe_plan(self) -> None:
        """What a run started now would train on: the session's task, its templates (name, K,
        sha256) and episodes; or why it would be refused."""
        from kdil_studio.errors import KdilError
        from kdil_studio.policy.train_session import plan_training
        from kdil_studio.session.session import Session

        try:
            plan = plan_training(Session(self.manager.session_dir), self.obs.value)
        except KdilError as exc:
            self.plan.content = f"**Cannot train yet**: {exc}"
            return
        task = plan["task"]
        lines = [f"Task **{task.name}**: roles {', '.join(f'`{r}`' for r in plan['roles'])}; "
                 f"**{len(plan['train'])} demonstrations** train, {len(plan['held_out'])} held out for the offline "
                 f"evaluation; {'rollouts in the simulator' if task.simulator else 'no simulator: offline evaluation'}."]
        if plan["templates"]:
            lines += ["", "| role | template | K | sha256 |", "|---|---|---|---|"]
            lines += [f"| {r} | {t['name']} | {t['keypoints']} | `{t['sha256'][7:19]}…` |"
                      for r, t in plan["templates"].items()]
            stale = [t["role"] for t in self.studio.templates_status() if not t["in_sync"]]
            if stale:
                lines += ["", f"The draft of {', '.join(stale)} differs from its template file: edit the draft to "
                              "write it (training uses the file)."]
        self.plan.content = "\n".join(lines)

    def start(self) -> Job:
        """Start training with the panel's values and show the new job."""
        job = self.manager.start_train(self.obs.value, int(self.steps.value), seed=int(self.seed.value),
                                       device=self.device.value, resume=bool(self.resume.value),
                                       tiny=bool(self.tiny.value))
        self.show(job)
        return job

    def _draw_empty(self) -> None:
        self.status.content = "No training job yet: choose the observation and press **Start training**."
        self._plot(None)

    def _draw_job(self, job: Job) -> None:
        p = self.manager.train_progress(job)
        self.progress.value = 100.0 * p.fraction
        self._plot(p)
        where = f"`runs/{job.run}` ({job.params['task']}, {job.params['obs']})"
        at = f"step {p.done} / {p.steps}" + (f", loss {p.loss[-1]:.4f}" if len(p.loss) else "")
        if p.first_chunk is not None:
            at += f", {describe_fit(p.first_chunk)}"
        if job.status == "running":
            if not len(p.step):
                self.status.content = f"**running** {where}: loading the demonstrations and matching first frames"
                return
            left = "" if p.seconds_per_step is None else \
                f", {p.seconds_per_step:.2f} s/step, about {_duration(p.seconds_per_step * (p.steps - p.done))} left"
            self.status.content = f"**running** {where}: {at}{left}"
        elif job.status == "finished":
            took = "" if job.ended is None else f" in {_duration(job.ended - job.started)}"
            self.status.content = f"**finished** {where}: {at}{took}"
        elif job.status == "stopped":
            self.status.content = f"**stopped** {where} at {at}; tick *Resume* to continue from its checkpoint"
        else:
            self.status.content = f"**failed** {where} at {at}{self._failure(job)}"

    def _plot(self, p: TrainProgress | None) -> None:
        n = -1 if p is None else len(p.step)
        if n == self._plotted:  # the log only grows: its length says whether it changed
            return
        self._plotted = n
        self.plot.data = _EMPTY if p is None or not n else (p.step.astype(np.float64), p.loss.astype(np.float64))
        held = None if p is None else p.heldout
        self.eval_plot.visible = held is not None and len(held[0]) > 0
        if self.eval_plot.visible:
            self.eval_plot.data = held
        self.first_chunk.visible = p is not None and p.first_chunk is not None
        if self.first_chunk.visible:
            self.first_chunk.content = f"{describe_fit(p.first_chunk)}\n\n*{self.FIRST_CHUNK_HINT}*"


class RolloutPanel(_JobPanel):
    """Run, instances, episodes, seed, device, chunk runtime → ``kdil-studio rollout``; success counter,
    results, replays."""

    kind = "rollout"

    def _build_inputs(self, gui: Any, guard: Callable) -> None:
        self.run = gui.add_dropdown("Run", [NONE], initial_value=NONE)
        self.instances = gui.add_dropdown("Instances", ("seen", "unseen"), initial_value="seen")
        self.episodes = gui.add_number("Episodes", 20, min=1, step=1)
        self.seed = gui.add_number("Seed", 0, min=0, step=1)
        self.device = gui.add_dropdown("Device", _devices(), initial_value="cpu")
        self.runtime = gui.add_dropdown("Chunk runtime", RUNTIMES, initial_value="torch")
        self.rematch = gui.add_number("Re-match every", 0, min=0, step=1,
                                      hint="Closed loop: re-match the keypoints every N control steps; 0 = open loop")
        self.start_button = gui.add_button("Start rollouts")
        self.stop_button = gui.add_button("Stop rollouts")
        self.start_button.on_click(guard(lambda e: self.start()))
        self.stop_button.on_click(guard(lambda e: self._stop()))

    def _build_outputs(self, gui: Any, guard: Callable) -> None:
        self.table = gui.add_markdown("")
        self.replay_choice = gui.add_dropdown("Replay episode", [NONE], initial_value=NONE)
        self.replay_info = gui.add_markdown("")
        self.web_button = gui.add_button("Open in the web viewer")
        self.replay_choice.on_update(guard(lambda e: self.draw()))
        self.web_button.on_click(guard(lambda e: self.open_web_viewer()))
        self._viewer: Any = None
        self._replays: dict[str, str] = {}  # replay_choice label -> rrd path relative to the session

    def refresh(self) -> None:
        with self._lock:
            runs = self.manager.runs() or [NONE]
            if tuple(runs) != tuple(self.run.options):
                self.run.options = runs
            super().refresh()

    def start(self) -> Job:
        """Start rollouts of the chosen run with the panel's values and show the new job."""
        if self.run.value == NONE:
            raise InputError("no run holds a checkpoint yet: train one in the Train tab first")
        job = self.manager.start_rollout(self.run.value, int(self.episodes.value), instances=self.instances.value,
                                         seed=int(self.seed.value), device=self.device.value,
                                         runtime=self.runtime.value, rematch_every=int(self.rematch.value) or None)
        self.show(job)
        return job

    def replay_path(self) -> str | None:
        """Absolute path of the chosen episode's recording (None when nothing is chosen)."""
        rrd = self._replays.get(self.replay_choice.value)
        return None if rrd is None else str(self.manager.session_dir / rrd)

    def open_web_viewer(self) -> str:
        """Serve the chosen episode in Rerun's web viewer (closing the previous one); its URL."""
        from kdil_studio.replay.viewer import open_viewer

        path = self.replay_path()
        if path is None:
            raise InputError("choose a recorded episode in *Replay episode* first")
        self.close_viewer()
        with socket.socket() as s:  # a port free now, so that two studios do not collide on one
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self._viewer = open_viewer(path, web=True, port=port, browser=False)
        self.draw()
        return self._viewer.url

    def close_viewer(self) -> None:
        """Stop the web viewer this panel opened, if any."""
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    def _draw_empty(self) -> None:
        self.status.content = "No rollouts yet: choose a trained run and press **Start rollouts**."
        self.table.content = ""
        self._draw_replays(())

    def _draw_job(self, job: Job) -> None:
        p = self.manager.rollout_progress(job)
        self.progress.value = 100.0 * p.done / p.episodes
        rate = f" ({100 * p.successes / p.done:.0f} %)" if p.done else ""
        where = f"`runs/{job.run}` on {job.params['instances']} instances, seed {job.params['seed']}"
        counter = f"**{p.successes} / {p.done} successes**{rate} after {p.done} of {p.episodes} episodes"
        if job.status == "running":
            head = f"**running** {where}: {counter}" if p.done else \
                f"**running** {where}: loading the policy, episode 1 of {p.episodes} under way"
        elif job.status == "failed":
            head = f"**failed** {where}: {counter}{self._failure(job)}"
        else:
            head = f"**{job.status}** {where}: {counter}"
        self.status.content = head
        lines = ["| ep | instance | seed | success | steps | reason | recorded |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['episode']} | {r['instance']} | {r['seed']} | {'yes' if r['success'] else 'no'} | "
                  f"{r['steps']} | {r['reason']} | {'yes' if r.get('rrd') else '-'} |" for r in p.rows]
        self.table.content = "\n".join(lines) if p.rows else ""
        self._draw_replays(p.rows)

    def _draw_replays(self, rows: tuple[dict[str, Any], ...]) -> None:
        replays = {f"episode {r['episode']} ({r['instance']}, {'success' if r['success'] else r['reason']})": r["rrd"]
                   for r in rows if r.get("rrd")}
        if replays != self._replays:
            self._replays = replays
            self.replay_choice.options = list(replays) or [NONE]
        path = self.replay_path()
        if path is None:
            self.replay_info.content = "Recorded episodes can be replayed here once a rollout has written them."
            return
        command = f"kdil-studio replay {shlex.quote(path)}"
        viewer = "" if self._viewer is None else f"\n\nWeb viewer: [{self._viewer.url}]({self._viewer.url})"
        self.replay_info.content = f"Replay it with\n\n```\n{command}\n{command} --web\n```{viewer}"


class JobPanels:
    """The Train and Rollout tabs of one studio server, over one :class:`JobManager`.

    Args:
        gui: the server's ``server.gui``.
        tabs: the tab group to add the two tabs to.
        manager: the session's jobs.
        guard: wraps every callback (the server's: KdilError becomes a notification).
        studio: the session's :class:`~kdil_studio.studio.model.Studio` (the Train tab shows its templates).
    """

    def __init__(self, gui: Any, tabs: Any, manager: JobManager, guard: Callable, studio: Any) -> None:
        self.manager = manager
        with tabs.add_tab("Train"):
            self.train = TrainPanel(gui, manager, guard, studio)
        with tabs.add_tab("Rollout"):
            self.rollout = RolloutPanel(gui, manager, guard)

    def refresh(self) -> None:
        """Redraw both tabs from the job records and outputs on disk."""
        self.train.refresh()
        self.rollout.refresh()

    def close(self) -> None:
        """Stop what the panels opened themselves (the web viewer); jobs keep running."""
        self.rollout.close_viewer()
