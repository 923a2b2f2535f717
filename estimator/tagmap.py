"""Tag map: the known AprilTags of a site, with their installation uncertainty (eq. [16]).

A tag's true pose is ``T_it = exp(eps^) T_bar_it`` with ``eps ~ N(0, Sigma_tau)`` in the
*world* (map) frame. Tag frame and corner order follow docs/conventions.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def tag_corners(size: float) -> np.ndarray:
    """Corners P_n (4, 3) in the tag frame: top-left, top-right, bottom-right, bottom-left."""
    h = 0.5 * float(size)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class Tag:
    """One installed tag: id, black-square edge ``size`` (m), mean pose ``T_it`` (tag -> map),
    and installation covariance ``Sigma`` (6x6, world frame, [rho; phi] order)."""

    id: int
    size: float
    T_it: np.ndarray
    Sigma: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))

    def corners_map(self) -> np.ndarray:
        """The four corners (4, 3) in the map frame at the mean pose."""
        P = tag_corners(self.size)
        return P @ self.T_it[:3, :3].T + self.T_it[:3, 3]


@dataclass(frozen=True)
class TagMap:
    family: str
    tags: dict[int, Tag]
    name: str = "map"

    def __contains__(self, tag_id: int) -> bool:
        return int(tag_id) in self.tags

    def __getitem__(self, tag_id: int) -> Tag:
        return self.tags[int(tag_id)]

    def __len__(self) -> int:
        return len(self.tags)

    @property
    def ids(self) -> list[int]:
        return sorted(self.tags)
