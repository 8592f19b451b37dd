"""The mapping YAML: which streams of a recording are which cameras and robot signals.

Read with PyYAML's ``safe_load``; :func:`load_mapping` checks the top level, each importer the
fields it reads (:mod:`.rosbag`, :mod:`.lerobot` document theirs).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from kdil_studio.errors import InputError


def load_mapping(path: Path, allowed: set[str]) -> dict[str, Any]:
    """The mapping at ``path`` (a YAML mapping whose keys are among ``allowed``)."""
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"mapping {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"mapping {path}: cannot read ({exc})") from None
    except yaml.YAMLError as exc:
        raise InputError(f"mapping {path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise InputError(f"mapping {path}: expected a YAML mapping with {', '.join(sorted(allowed))}")
    unknown = sorted(set(map(str, data)) - allowed)
    if unknown:
        raise InputError(f"mapping {path}: {unknown[0]}: unknown field (fields: {', '.join(sorted(allowed))})")
    return data


def field(data: dict, key: str, kind: type | tuple[type, ...], where: str, default: Any = ...) -> Any:
    """``data[key]`` of type ``kind``, or ``default`` when absent (no default: required)."""
    if key not in data or data[key] is None:
        if default is ...:
            raise InputError(f"{where}.{key}: missing")
        return default
    value = data[key]
    if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise InputError(f"{where}.{key}: expected {getattr(kind, '__name__', kind)}, got {value!r}")
    if not isinstance(value, kind):
        raise InputError(f"{where}.{key}: expected {getattr(kind, '__name__', kind)}, got {value!r}")
    return value
