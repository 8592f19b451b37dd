"""Rerun replay: episodes and rollouts logged to ``.rrd`` files, and opening them in Rerun's viewer.

- :mod:`~kdil_studio.replay.record`: the entity tree, timelines, blueprint and one logging function per thing logged.
- :mod:`~kdil_studio.replay.matches`: top-1, coarse and fine matches of a frame on one cloud.
- :mod:`~kdil_studio.replay.rollout`: the recorder a rollout reports to.
- :mod:`~kdil_studio.replay.demo`: recording a dataset episode.
- :mod:`~kdil_studio.replay.viewer`: the native or web viewer.
- :mod:`~kdil_studio.replay.commands`: ``kdil-studio replay``.
"""
