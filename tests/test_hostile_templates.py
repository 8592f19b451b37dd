"""Bad-input corpus, template files: every spoiled template is refused by ``template validate``
and ``template show`` with one ``error:`` line, exit 2, and nothing written (tests/_hostile.py)."""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Callable
from pathlib import Path

import pytest

from _hostile import assert_refused, kdil, make_template_dict, tree_digest

TEMPLATE = make_template_dict(dim=8, k=4)


def _set(path: str, value: object) -> Callable[[dict], None]:
    """Set the dotted ``path`` (list indices as numbers) of the template dict to ``value``."""
    def change(d: dict) -> None:
        *head, last = [int(p) if p.isdigit() else p for p in path.split(".")]
        for p in head:
            d = d[p]
        d[last] = value
    return change


def _drop(path: str) -> Callable[[dict], None]:
    def change(d: dict) -> None:
        *head, last = [int(p) if p.isdigit() else p for p in path.split(".")]
        for p in head:
            d = d[p]
        del d[last]
    return change


def _nested(depth: int, open_: str = "[", close: str = "]") -> str:
    return open_ * depth + close * depth


DICT_CASES: dict[str, Callable[[dict], None]] = {
    # top level
    "schema_version_missing": _drop("schema_version"),
    "schema_version_99": _set("schema_version", 99),
    "schema_version_text": _set("schema_version", "1"),
    "schema_version_float": _set("schema_version", 1.5),
    "schema_version_bool": _set("schema_version", True),
    "schema_version_huge": _set("schema_version", 10**400),
    "name_missing": _drop("name"),
    "name_empty": _set("name", ""),
    "name_number": _set("name", 3),
    "name_300_chars": _set("name", "m" * 300),
    "name_20k_chars": _set("name", "m" * 20_000),
    "name_traversal": _set("name", "../../etc"),
    "name_slash": _set("name", "a/b"),
    "name_newline": _set("name", "mug\nrm -rf"),
    "name_nul": _set("name", "mug\x00"),
    "surface_text": _set("surface", "dense"),
    "surface_two_points": _set("surface", [[0, 0, 0], [1, 1, 1]]),
    "surface_point_nan": _set("surface", [[0, 0, 0], [1, 1, 1], [float("nan"), 0, 0]]),
    "surface_point_1e400": _set("surface", [[0, 0, 0], [1, 1, 1], [10**400, 0, 0]]),
    "surface_5000_points": _set("surface", [[0, 0, 0]] * 5000),
    "category_missing": _drop("category"),
    "category_list": _set("category", ["mug"]),
    "category_300_chars": _set("category", "c" * 300),
    "unknown_top_field": _set("extra", 1),
    # backend
    "backend_missing": _drop("backend"),
    "backend_null": _set("backend", None),
    "backend_list": _set("backend", []),
    "backend_without_dim": _drop("backend.dim"),
    "backend_dim_text": _set("backend.dim", "8"),
    "backend_dim_zero": _set("backend.dim", 0),
    "backend_dim_negative": _set("backend.dim", -8),
    "backend_dim_wrong": _set("backend.dim", 9),
    "backend_dim_huge": _set("backend.dim", 10**400),
    "backend_dim_float_overflow": _set("backend.dim", 1e308 * 10),  # json.dumps writes Infinity
    "backend_name_missing": _drop("backend.name"),
    "backend_name_number": _set("backend.name", 5),
    "backend_name_300": _set("backend.name", "b" * 300),
    "backend_hash_missing": _drop("backend.weights_hash"),
    "backend_hash_number": _set("backend.weights_hash", 0),
    "backend_unknown_field": _set("backend.x", 1),
    # keypoints
    "keypoints_missing": _drop("keypoints"),
    "keypoints_object": _set("keypoints", {}),
    "keypoints_empty": _set("keypoints", []),
    "keypoints_two": lambda d: d.__setitem__("keypoints", d["keypoints"][:2]),
    "keypoints_200": lambda d: d.__setitem__("keypoints", [dict(d["keypoints"][0], name=f"k{i}") for i in range(200)]),
    "keypoint_not_object": _set("keypoints.1", "rim"),
    "keypoint_null": _set("keypoints.1", None),
    "keypoint_name_missing": _drop("keypoints.0.name"),
    "keypoint_name_empty": _set("keypoints.0.name", ""),
    "keypoint_name_number": _set("keypoints.0.name", 1),
    "keypoint_name_300": _set("keypoints.0.name", "k" * 300),
    "keypoint_name_1M": _set("keypoints.0.name", "k" * 1_000_000),
    "keypoint_name_duplicate": lambda d: d["keypoints"][1].__setitem__("name", d["keypoints"][0]["name"]),
    "keypoint_name_control": _set("keypoints.0.name", "a\x07b"),
    "keypoint_unknown_field": _set("keypoints.0.colour", "red"),
    "position_missing": _drop("keypoints.0.position"),
    "position_two": _set("keypoints.0.position", [0.0, 0.0]),
    "position_four": _set("keypoints.0.position", [0.0, 0.0, 0.0, 0.0]),
    "position_text": _set("keypoints.0.position", ["a", "b", "c"]),
    "position_nan": _set("keypoints.0.position", [float("nan"), 0.0, 0.0]),
    "position_inf": _set("keypoints.0.position", [float("inf"), 0.0, 0.0]),
    "position_1e400": _set("keypoints.0.position", [10**400, 0, 0]),
    "position_1e39": _set("keypoints.0.position", [1e39, 0.0, 0.0]),
    "position_bool": _set("keypoints.0.position", [True, False, True]),
    "position_nested": _set("keypoints.0.position", [[0.0], [0.0], [0.0]]),
    "position_null": _set("keypoints.0.position", None),
    "feature_missing": _drop("keypoints.0.feature"),
    "feature_short": lambda d: d["keypoints"][0].__setitem__("feature", d["keypoints"][0]["feature"][:5]),
    "feature_long": lambda d: d["keypoints"][0].__setitem__("feature", d["keypoints"][0]["feature"] * 2),
    "feature_text": _set("keypoints.0.feature", ["x"] * 8),
    "feature_nan": _set("keypoints.0.feature", [float("nan")] * 8),
    "feature_1e400": _set("keypoints.0.feature", [10**400] * 8),
    "feature_all_zero": _set("keypoints.0.feature", [0.0] * 8),
    "all_features_zero": lambda d: [kp.__setitem__("feature", [0.0] * 8) for kp in d["keypoints"]],
    "feature_object": _set("keypoints.0.feature", {"0": 1.0}),
    "pixel_zz": _set("keypoints.0.pixel", "zz"),
    "pixel_negative": lambda d: d["keypoints"][0].update(pixel=[-1, 5], camera=0),
    "pixel_float": lambda d: d["keypoints"][0].update(pixel=[1.5, 5], camera=0),
    "pixel_three": lambda d: d["keypoints"][0].update(pixel=[1, 2, 3], camera=0),
    "pixel_without_camera": _set("keypoints.0.pixel", [1, 2]),
    "camera_without_pixel": _set("keypoints.0.camera", 0),
    "pixel_huge": lambda d: d["keypoints"][0].update(pixel=[10**400, 2], camera=0),
    "camera_text": lambda d: d["keypoints"][0].update(pixel=[1, 2], camera="front"),
    "camera_negative": lambda d: d["keypoints"][0].update(pixel=[1, 2], camera=-1),
    # provenance
    "provenance_missing": _drop("provenance"),
    "provenance_list": _set("provenance", []),
    "provenance_episode_text": _set("provenance.episode", "one"),
    "provenance_episode_negative": _set("provenance.episode", -1),
    "provenance_frame_huge": _set("provenance.frame", 10**400),
    "provenance_created_bad": _set("provenance.created", "yesterday"),
    "provenance_created_number": _set("provenance.created", 20250101),
    "provenance_session_300": _set("provenance.session", "s" * 300),
    "provenance_unknown": _set("provenance.who", "me"),
}

RAW_CASES: dict[str, bytes] = {
    "empty_file": b"",
    "whitespace": b"   \n\t",
    "truncated": json.dumps(TEMPLATE).encode()[:200],
    "not_json": b"{not json",
    "json_list": b"[1, 2, 3]",
    "json_string": b'"a template"',
    "json_number": b"42",
    "json_null": b"null",
    "json_true": b"true",
    "huge_integer": b"1" + b"0" * 400,
    "nested_lists_100k": _nested(100_000).encode(),
    "nested_objects_100k": ('{"a":' * 100_000 + "1" + "}" * 100_000).encode(),
    "nested_in_field": json.dumps(TEMPLATE).replace('"category": "mug"', '"category": ' + _nested(50_000)).encode(),
    "int_10_400_in_field": json.dumps(TEMPLATE).replace('"schema_version": 1', '"schema_version": 1' + "0" * 400).encode(),
    "float_1e400_in_position": json.dumps(TEMPLATE).replace("[-0.", "[1e400, -0.", 1).encode(),
    "nan_literal": json.dumps(TEMPLATE).replace("[-0.", "[NaN, -0.", 1).encode(),
    "binary_garbage": bytes(range(256)) * 4,
    "utf16": json.dumps(TEMPLATE).encode("utf-16"),
    "latin1_name": json.dumps(TEMPLATE).replace("synthetic-mug", "t\\u00e9").encode().replace(b"\\u00e9", b"\xe9"),
    "bom_then_garbage": b"\xef\xbb\xbf{\x00}",
    "duplicate_keys_trailing": json.dumps(TEMPLATE).encode() + b" trailing",
    "two_documents": json.dumps(TEMPLATE).encode() * 2,
    "zero_bytes": b"\x00" * 4096,
}


@pytest.mark.parametrize("command", ["validate", "show"])
@pytest.mark.parametrize("case", sorted(DICT_CASES))
def test_spoiled_template_field(case: str, command: str, tmp_path: Path) -> None:
    data = copy.deepcopy(TEMPLATE)
    DICT_CASES[case](data)
    path = tmp_path / "t.json"
    path.write_text(json.dumps(data))
    before = tree_digest(tmp_path)
    assert_refused(kdil("template", command, str(path)), before, tmp_path)


@pytest.mark.parametrize("command", ["validate", "show"])
@pytest.mark.parametrize("case", sorted(RAW_CASES))
def test_spoiled_template_bytes(case: str, command: str, tmp_path: Path) -> None:
    path = tmp_path / "t.json"
    path.write_bytes(RAW_CASES[case])
    before = tree_digest(tmp_path)
    assert_refused(kdil("template", command, str(path)), before, tmp_path)


@pytest.mark.parametrize("command", ["validate", "show"])
@pytest.mark.parametrize("case", ["dev_zero", "fifo", "folder", "missing", "name_300_chars", "symlink_loop",
                                  "dev_null", "no_read_permission"])
def test_template_path_is_not_a_file(case: str, command: str, tmp_path: Path, monkeypatch) -> None:
    target = tmp_path / "t.json"
    if case == "dev_zero":
        target = Path("/dev/zero")
    elif case == "dev_null":
        target = Path("/dev/null")
    elif case == "fifo":
        os.mkfifo(target)  # no writer ever comes: opening it to read would wait forever
    elif case == "folder":
        target.mkdir()
    elif case == "name_300_chars":
        target = tmp_path / ("t" * 300 + ".json")
    elif case == "symlink_loop":
        target.symlink_to(target)
    elif case == "no_read_permission":
        target.write_text(json.dumps(TEMPLATE))
        def refuse(*args, **kwargs):
            raise PermissionError(13, "Permission denied", str(target))
        monkeypatch.setattr("kdil_studio.io.open", refuse, raising=False)  # root reads through chmod 000
    before = tree_digest(tmp_path)
    assert_refused(kdil("template", command, str(target)), before, tmp_path)
