"""What ``match``'s ``fine_from`` saves the tracker (docs/deploy.md, the template's surface).

A tracked fit below ``TrackParams.min_score`` is thrown away for the full fit. Before
``fine_from`` it was refined first, and with a template surface that refinement is the ICP stage.
This times ``track_scene`` inside ``bench latency``'s frame loop (``frame_latency``: the mug pushed
8 cm and turned 30 degrees, 10 repeats after one untimed) with the tracker as shipped and with
``fine_from`` dropped (the old behaviour), in turns, and prints the median ms of the frames where a
role fell back and of the frames where none did.

usage: MUJOCO_GL=egl python fallback.py setup ROOT   # 6 mug demos; coaster and mug templates FPS-sampled
                                                     # in the studio on episode 0 (with surfaces); runs
                                                     # ROOT/lat/runs/surf and .../nosurf (template drop-surface)
       MUJOCO_GL=egl python fallback.py RUN
"""
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import kdil_studio.matching.track as track
import kdil_studio.policy.observe as observe
from kdil_studio.bench.frame_latency import frame_latency
from kdil_studio.matching import pipeline


def setup(root: Path) -> None:
    from kdil_studio.session.store import SessionStore
    from kdil_studio.studio.model import Studio

    cli = [sys.executable, "-m", "kdil_studio.cli"]
    subprocess.run(cli + ["sim", "generate", "--task", "mug", "--episodes", "6", "--session", "lat", "--root", str(root)],
                   check=True)
    studio = Studio(SessionStore(root / "lat"))
    studio.set_frame(episode=0, frame=0)
    bare = root / "lat-no-surface"
    bare.mkdir(exist_ok=True)
    for role in studio.roles():
        studio.set_object(role)
        studio.sample(k=12, seed=0)
        (bare / f"{role}.json").write_bytes((root / "lat" / "templates" / f"{role}.json").read_bytes())
        subprocess.run(cli + ["template", "drop-surface", str(bare / f"{role}.json")], check=True)
    for run, extra in (("surf", []), ("nosurf", ["--templates", str(bare)])):
        subprocess.run(cli + ["train", "lat", "--root", str(root), "--steps", "20", "--run", run] + extra, check=True)


def compare(run: str) -> None:
    shipped = observe.track_scene
    timed = []

    def timed_track(*args, **kwargs):
        start = time.perf_counter()
        result = shipped(*args, **kwargs)
        timed.append((1000 * (time.perf_counter() - start), result.modes))
        return result

    def without_fine_from(*args, fine_from=0.0, **kwargs):
        return pipeline.match(*args, **kwargs)

    observe.track_scene = timed_track
    for label in ("fine_from", "old", "fine_from", "old"):
        track.match = pipeline.match if label == "fine_from" else without_fine_from
        timed.clear()
        frame_latency(run, repeats=10, runtime="onnx")
        fell = [ms for ms, modes in timed if track.TrackMode.FULL in modes]
        kept = [ms for ms, modes in timed if track.TrackMode.FULL not in modes]
        print(f"{label}: frames with a fallback {len(fell)}, median {np.median(fell):.0f} ms; "
              f"without {len(kept)}, median {np.median(kept):.0f} ms", flush=True)


if __name__ == "__main__":
    setup(Path(sys.argv[2])) if sys.argv[1] == "setup" else compare(sys.argv[1])
