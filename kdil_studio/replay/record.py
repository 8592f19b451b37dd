"""Logging one episode to a Rerun ``.rrd`` file: one function per thing logged.

Entity tree (all geometry in the robot base frame, metres; ``world`` is z up)::

    world/camera/<cam>            Transform3D T_base_cam + Pinhole (static)
    world/camera/<cam>/rgb        EncodedImage, JPEG                 (image steps)
    world/camera/<cam>/depth      DepthImage, uint16 mm              (image steps)
    world/cloud                   Points3D, fused cloud, decimated   (image steps)
    world/keypoints/<method>      Points3D, matched keypoints        (step 0)
    world/keypoints/<method>/links LineStrips3D, the template links  (step 0)
    world/keypoints/gt            Points3D, ground truth             (step 0, and each re-match)
    world/keypoints/tracked       Points3D, closed loop's re-matched keypoints (each re-match)
    world/ee                      Transform3D, end-effector pose     (every step)
    world/ee/gripper              LineStrips3D, the finger opening   (every step)
    world/plan                    LineStrips3D, a predicted chunk's positions (each re-plan)
    plots/state/{position,rotation,gripper}   Scalars (every step)
    plots/action/{position,rotation,gripper}  Scalars (every step)
    episode/info                  TextDocument (static)
    episode/outcome               TextLog, success or the stop reason (the stop step)

Timelines: ``step`` (control step, sequence) and ``time`` (``step / CONTROL_HZ``
seconds). Row ``t`` holds the state before action ``t`` and that action; the outcome is
logged at the step the episode stopped (its length).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from kdil_studio.data.episode import CONTROL_HZ
from kdil_studio.geometry.camera import Camera
from kdil_studio.geometry.cloud import Box, View, lift_views
from kdil_studio.geometry.transforms import rotation_from_6d
from kdil_studio.io import new_file_mode

if TYPE_CHECKING:
    from kdil_studio.replay.matches import FrameMatches

APPLICATION_ID = "kdil-studio"
"""The Rerun application id of every recording."""
STEP, TIME = "step", "time"
"""The two timelines."""
CLOUD_STRIDE = 3
"""The logged cloud lifts every this-many-th pixel along each image axis."""
CLOUD_VOXEL_M = 0.008
"""Voxel edge of the logged (decimated) cloud, metres."""
JPEG_QUALITY = 85
"""Quality of the compressed RGB images (OpenCV's 0-100)."""
METHOD_COLORS = {"top1": (255, 140, 0), "coarse": (40, 120, 255), "fine": (20, 200, 60), "gt": (230, 30, 200),
                 "tracked": (0, 210, 210)}
"""RGB color of each keypoint entity."""
STATE_PARTS = {"position": (slice(0, 3), ["x", "y", "z"]),
               "rotation": (slice(3, 9), [f"r{i}" for i in range(6)]),
               "gripper": (slice(9, 10), ["width"])}
"""Plot entity -> (slice of the (10,) state / action, series names)."""


class Recording:
    """One episode's ``.rrd``, written atomically: logged to a temp file beside ``path``,
    renamed over it by :meth:`close` (a crash leaves no half file at ``path``).

    Opening names the recording after the file and logs the static ``world`` axes (z up),
    the end-effector's axes and the plots' series names. Use as a
    context manager; on an exception the temp file is removed.

    Args:
        path: the ``.rrd`` file to write (parent folders are created).
        cameras: the cameras whose views the blueprint shows.
        workspace: the box the logged cloud is cropped to (the run's or session's cloud config), or None.
    """

    def __init__(self, path: str | Path, cameras: Sequence[Camera], workspace: Box | None = None) -> None:
        self.path = Path(path)
        self.workspace = workspace
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        os.fchmod(fd, new_file_mode())  # the mode of a plain new file, not the temp file's 0o600
        os.close(fd)
        self._tmp = Path(tmp)
        self.stream = rr.RecordingStream(APPLICATION_ID)
        self.stream.set_log_time_enabled(False)
        self.stream.set_log_tick_enabled(False)
        self.stream.save(self._tmp, default_blueprint=blueprint([c.name for c in cameras]))
        self.stream.send_recording_name(self.path.stem)
        self.stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.stream.log("world/ee", rr.TransformAxes3D(0.05), static=True)
        for kind in ("state", "action"):
            for part, (_, names) in STATE_PARTS.items():
                self.stream.log(f"plots/{kind}/{part}", rr.SeriesLines(names=names), static=True)

    def set_step(self, step: int) -> None:
        """Put the next rows at control step ``step`` (both timelines)."""
        self.stream.set_time(STEP, sequence=int(step))
        self.stream.set_time(TIME, duration=int(step) / CONTROL_HZ)

    def close(self) -> Path:
        """Flush, write the footer and move the file into place; returns ``path``."""
        self.stream.flush()
        self.stream.disconnect()
        with open(self._tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Drop the recording (the temp file is removed, ``path`` is untouched)."""
        self.stream.disconnect()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def blueprint(camera_names: Sequence[str]) -> rrb.Blueprint:
    """The layout a recording opens on: the 3D world, each camera's RGB and depth, the plots."""
    cams = [rrb.Vertical(rrb.Spatial2DView(origin=f"world/camera/{n}", contents="$origin/rgb", name=f"{n} rgb"),
                         rrb.Spatial2DView(origin=f"world/camera/{n}", contents="$origin/depth", name=f"{n} depth"))
            for n in camera_names]
    plots = [rrb.TimeSeriesView(origin=f"plots/{kind}/{part}", name=f"{kind} {part}")
             for part in STATE_PARTS for kind in ("state", "action")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(origin="world", name="world"), rrb.Horizontal(*cams), row_shares=[3, 2]),
            rrb.Vertical(rrb.Grid(*plots), rrb.TextLogView(origin="episode", name="outcome"), row_shares=[4, 1]),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def log_info(rec: Recording, text: str) -> None:
    """``episode/info``: a static markdown description (task, instance, seed, source...)."""
    rec.stream.log("episode/info", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)


def log_cameras(rec: Recording, cameras: Sequence[Camera]) -> None:
    """``world/camera/<cam>``: each camera's extrinsics and pinhole (OpenCV axes), static."""
    for cam in cameras:
        path = f"world/camera/{cam.name}"
        rec.stream.log(path, rr.Transform3D(translation=cam.T_base_cam[:3, 3], mat3x3=cam.T_base_cam[:3, :3]),
                       static=True)
        rec.stream.log(path, rr.Pinhole(image_from_camera=cam.K(), resolution=[cam.width, cam.height],
                                        camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1), static=True)


def log_images(rec: Recording, frame: dict[str, np.ndarray], cameras: Sequence[Camera]) -> None:
    """``world/camera/<cam>/rgb`` (JPEG) and ``/depth`` of a frame at the current step.

    Args:
        frame: ``<cam>/rgb`` (H, W, 3) uint8 and ``<cam>/depth`` (H, W) uint16 mm per camera.
    """
    for cam in cameras:
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(frame[f"{cam.name}/rgb"][..., ::-1]),
                                [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        rec.stream.log(f"world/camera/{cam.name}/rgb", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
        rec.stream.log(f"world/camera/{cam.name}/depth", rr.DepthImage(frame[f"{cam.name}/depth"], meter=1000.0))


def log_cloud(rec: Recording, frame: dict[str, np.ndarray], cameras: Sequence[Camera],
              stride: int = CLOUD_STRIDE, voxel: float = CLOUD_VOXEL_M) -> None:
    """``world/cloud``: every ``stride``-th pixel of the frame's cameras lifted, fused, cropped
    to the recording's workspace and voxel-downsampled (edge ``voxel`` metres), colored by RGB."""
    views = []
    for i, cam in enumerate(cameras):
        mask = np.zeros((cam.height, cam.width), dtype=bool)
        mask[::stride, ::stride] = True
        views.append(View(frame[f"{cam.name}/rgb"], frame[f"{cam.name}/depth"], cam, i, mask=mask))
    cloud = lift_views(views, rec.workspace, voxel)
    rec.stream.log("world/cloud", rr.Points3D(cloud.points, colors=cloud.colors, radii=voxel / 2))


def log_frame(rec: Recording, frame: dict[str, np.ndarray], cameras: Sequence[Camera]) -> None:
    """A frame's images (:func:`log_images`) and decimated cloud (:func:`log_cloud`) at the current step."""
    log_images(rec, frame, cameras)
    log_cloud(rec, frame, cameras)


def log_matches(rec: Recording, matches: FrameMatches) -> None:
    """``world/keypoints/{top1,coarse,fine}`` with their template links, at the current step."""
    for method in matches.results:
        log_keypoints(rec, method, matches.positions(method), matches.labels(method), matches.links())


def log_keypoints(rec: Recording, name: str, positions: np.ndarray, labels: Sequence[str] | None,
                  links: Sequence[np.ndarray] = ()) -> None:
    """``world/keypoints/<name>`` and, when given, ``world/keypoints/<name>/links``.

    Args:
        name: "top1", "coarse", "fine", "gt" or "tracked".
        positions: (K, 3) float32 base frame, metres.
        labels: K labels (``<role>/<keypoint>``), or None.
        links: (E, 2) int index pairs into ``positions``, one array per template.
    """
    color = METHOD_COLORS[name]
    rec.stream.log(f"world/keypoints/{name}", rr.Points3D(positions, labels=list(labels) if labels else None, colors=color, radii=0.006))
    edges = np.concatenate(list(links)) if len(links) else np.zeros((0, 2), np.int64)
    if len(edges):
        rec.stream.log(f"world/keypoints/{name}/links",
                       rr.LineStrips3D(positions[edges], colors=color, radii=0.0015))


def log_robot(rec: Recording, state: np.ndarray) -> None:
    """``world/ee`` (pose), ``world/ee/gripper`` (opening) and ``plots/state/*`` of a (10,) state:
    TCP position (m), 6D rotation, gripper width (m)."""
    state = np.asarray(state, dtype=np.float32)
    rec.stream.log("world/ee", rr.Transform3D(translation=state[:3], mat3x3=rotation_from_6d(state[3:9])))
    half = float(state[9]) / 2
    rec.stream.log("world/ee/gripper", rr.LineStrips3D([[[0, -half, 0], [0, half, 0]]], radii=0.003))
    _log_scalars(rec, "state", state)


def log_action(rec: Recording, action: np.ndarray) -> None:
    """``plots/action/*`` of a (10,) action (the target state, same layout)."""
    _log_scalars(rec, "action", np.asarray(action, dtype=np.float32))


def _log_scalars(rec: Recording, kind: str, values: np.ndarray) -> None:
    for part, (sl, _) in STATE_PARTS.items():
        rec.stream.log(f"plots/{kind}/{part}", rr.Scalars(values[sl].astype(np.float64)))


def log_plan(rec: Recording, chunk: np.ndarray) -> None:
    """``world/plan``: the positions of a predicted (H, 10) action chunk as one line strip."""
    rec.stream.log("world/plan", rr.LineStrips3D([np.asarray(chunk, np.float32)[:, :3]], colors=(255, 220, 0),
                                                 radii=0.002))


def log_outcome(rec: Recording, success: bool, reason: str) -> None:
    """``episode/outcome``: "success" (INFO) or "failure: <reason>" (WARN)."""
    text = "success" if success else f"failure: {reason}"
    rec.stream.log("episode/outcome", rr.TextLog(text, level=rr.TextLogLevel.INFO if success else rr.TextLogLevel.WARN))
