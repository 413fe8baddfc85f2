"""The one transform between map pixels and MAVLink LOCAL_NED metres (docs/model.md, "Frames and MAVLink").

Map px have x to the right (East) and y down (South). With scale s m/px and the NED origin at map
point ``origin_px`` (default: the arena's bottom-left corner, so the whole map has north, east ≥ 0)::

    north = (origin_y − y)·s        east = (x − origin_x)·s        down = z (constant)

``to_px`` is its exact inverse. Velocities and displacements use the same axes without the offset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Default scale: 0.1 m per px (a 600-px arena is 60 m across).
DEFAULT_SCALE_M_PER_PX = 0.1


@dataclass(frozen=True)
class MapFrame:
    """px ↔ LOCAL_NED for one map."""

    scale: float = DEFAULT_SCALE_M_PER_PX
    """Metres per pixel."""
    origin_px: tuple[float, float] = (0.0, 600.0)
    """Map point (x, y) in px that is the LOCAL_NED origin."""
    down_m: float = 0.0
    """Constant NED down coordinate of the vehicle."""

    @classmethod
    def for_map(
        cls, height_px: float, scale: float = DEFAULT_SCALE_M_PER_PX, offset_ne: tuple[float, float] = (0.0, 0.0)
    ) -> MapFrame:
        """Frame with the map's bottom-left corner at NED (offset_n, offset_e)."""
        ox = -offset_ne[1] / scale
        oy = height_px + offset_ne[0] / scale
        return cls(scale=scale, origin_px=(ox, oy))

    def to_ned(self, xy: np.ndarray) -> np.ndarray:
        """(…, 2) px → (…, 2) (north, east) metres."""
        xy = np.asarray(xy, dtype=np.float64)
        north = (self.origin_px[1] - xy[..., 1]) * self.scale
        east = (xy[..., 0] - self.origin_px[0]) * self.scale
        return np.stack([north, east], axis=-1)

    def to_px(self, ne: np.ndarray) -> np.ndarray:
        """(…, 2) (north, east) metres → (…, 2) px."""
        ne = np.asarray(ne, dtype=np.float64)
        x = ne[..., 1] / self.scale + self.origin_px[0]
        y = self.origin_px[1] - ne[..., 0] / self.scale
        return np.stack([x, y], axis=-1)

    def delta_to_ned(self, dxy: np.ndarray) -> np.ndarray:
        """A displacement (…, 2) px → (…, 2) (north, east) metres."""
        d = np.asarray(dxy, dtype=np.float64)
        return np.stack([-d[..., 1] * self.scale, d[..., 0] * self.scale], axis=-1)

    def delta_to_px(self, dne: np.ndarray) -> np.ndarray:
        d = np.asarray(dne, dtype=np.float64)
        return np.stack([d[..., 1] / self.scale, -d[..., 0] / self.scale], axis=-1)
