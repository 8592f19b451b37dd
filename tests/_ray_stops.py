"""Stops ``argv[2]`` maps early on the Ray cluster at ``argv[1]`` (HOST:PORT), each at an item
that fails at once while the others are finishing; prints ``survived``. Run in its own process
by tests/test_scale.py: with ``ray.cancel`` the driver aborted within some 30 stops."""

from __future__ import annotations

import sys
from dataclasses import dataclass

from kdil_studio.errors import InputError
from kdil_studio.fanout import RaySpec, ordered_map


@dataclass(frozen=True)
class RefuseOne:
    """Returns its int; refuses ``bad``."""

    bad: int

    def __call__(self, x: int) -> int:
        if x == self.bad:
            raise InputError("refused")
        return x


if __name__ == "__main__":
    for stop in range(int(sys.argv[2])):
        try:
            list(ordered_map(RefuseOne(stop % 3), list(range(8)), RaySpec(address=sys.argv[1])))
        except InputError:
            pass
    print("survived")
