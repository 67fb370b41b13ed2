"""The merged map as a picture, in the report's colour scheme (Fig. 3.15)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image

from robotd.merge.grid import FREE, OCC, GridMap
from robotd.merge.raster import on_canvas


def merged_png(maps: list[GridMap], rotations: list[float], path: Path, scale: int = 1) -> None:
    """Fig. 3.15: every robot on its own colour channel (green, red, blue, then again),
    occupied darker, free lighter, grey where nobody knows the cell; map 0's frame.
    ``scale`` pixels per cell."""
    ref = maps[0]
    half_cells = math.ceil(max(m.extent() for m in maps) / ref.resolution) + 2
    rgb = np.full((2 * half_cells, 2 * half_cells, 3), 128, np.uint8)
    for k, (m, th) in enumerate(zip(maps, rotations, strict=True)):
        codes = on_canvas(m, half_cells, ref.resolution, th - m.yaw + ref.yaw, (0.0, 0.0))
        ch = (1, 0, 2)[k % 3]
        rgb[..., ch][codes == FREE] = 255
        rgb[..., ch][codes == OCC] = 0
    rgb = rgb[::-1].repeat(scale, axis=0).repeat(scale, axis=1)
    Image.fromarray(rgb).save(path)
