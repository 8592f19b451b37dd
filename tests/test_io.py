"""Atomic writes: whole files or none, with the permissions a plain write would give."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from kdil_studio import io
from kdil_studio.io import atomic_write_bytes, atomic_write_text


def test_new_files_follow_the_umask_and_replaced_files_keep_their_mode(tmp_path: Path) -> None:
    umask = os.umask(0o027)
    io.new_file_mode.cache_clear()  # the mode is read once per process
    try:
        atomic_write_text(tmp_path / "a.json", "{}")
        assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640  # not the temp file's 0o600
    finally:
        os.umask(umask)
        io.new_file_mode.cache_clear()
    (tmp_path / "a.json").chmod(0o604)
    atomic_write_text(tmp_path / "a.json", "[]")
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o604
    assert (tmp_path / "a.json").read_text() == "[]"


def test_a_failed_write_leaves_the_old_file_and_no_temp_file(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "w.bin"
    atomic_write_bytes(target, b"old")
    with pytest.raises(TypeError):
        atomic_write_bytes(target, "not bytes")  # type: ignore[arg-type]  # fails inside the write
    assert target.read_bytes() == b"old"
    assert [p.name for p in target.parent.iterdir()] == ["w.bin"]
