"""Read ROS map_server maps (PGM + YAML) with the extra ``center: [x, y]`` key (§3.3).

Only what map_server's ``mode: trinary`` does: p = (255 - v) / 255 (or v / 255 with
``negate``), occupied above ``occupied_thresh``, free below ``free_thresh``, unknown between.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from robotd.merge.grid import FREE, OCC, UNKNOWN, GridMap


class MapFileError(ValueError):
    """A map YAML or image that cannot be used; the message names the file."""


def _number_list(meta: dict[str, Any], key: str, n: int, path: Path) -> list[float]:
    value = meta.get(key)
    if not isinstance(value, list) or len(value) < n:
        raise MapFileError(f"{path}: `{key}` must be a list of at least {n} numbers")
    try:
        return [float(v) for v in value[:n]]
    except (TypeError, ValueError):
        raise MapFileError(f"{path}: `{key}` must hold numbers") from None


def read_map(path: str | Path) -> GridMap:
    """Load one map; its name is the YAML file's stem."""
    path = Path(path)
    try:
        meta = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise MapFileError(f"{path}: {exc}") from None
    if not isinstance(meta, dict) or "image" not in meta or "resolution" not in meta:
        raise MapFileError(f"{path}: not a map_server YAML (needs image, resolution)")
    mode = str(meta.get("mode", "trinary"))
    if mode != "trinary":
        raise MapFileError(f"{path}: mode {mode!r} not supported (only trinary)")
    origin = _number_list(meta, "origin", 3, path)
    center = _number_list(meta, "center", 2, path)
    try:
        resolution = float(meta["resolution"])
        occ_t = float(meta.get("occupied_thresh", 0.65))
        free_t = float(meta.get("free_thresh", 0.196))
        negate = bool(int(meta.get("negate", 0)))
    except (TypeError, ValueError):
        raise MapFileError(f"{path}: resolution/thresholds/negate must be numbers") from None
    if resolution <= 0.0:
        raise MapFileError(f"{path}: resolution must be positive")
    image = Path(str(meta["image"]))
    if not image.is_absolute():
        image = path.parent / image
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(image) as img:
            pixels = np.asarray(img.convert("L"), dtype=np.float64)
    except (OSError, UnidentifiedImageError) as exc:
        raise MapFileError(f"{image}: {exc}") from None
    p = pixels / 255.0 if negate else (255.0 - pixels) / 255.0
    codes = np.full(p.shape, UNKNOWN, np.uint8)
    codes[p < free_t] = FREE
    codes[p > occ_t] = OCC
    # image row 0 is the top of the map; grid row 0 is the bottom
    return GridMap(
        np.ascontiguousarray(codes[::-1]),
        resolution,
        (origin[0], origin[1]),
        (center[0], center[1]),
        origin[2],
        path.stem,
    )


PIXELS = {UNKNOWN: 205, FREE: 254, OCC: 0}
"""map_saver's grey levels: occupied black, free white, unknown grey."""


def write_map(m: GridMap, path: str | Path, comment: str = "robotd") -> Path:
    """Write a map as map_saver does (PGM beside the YAML, named after it) with the extra
    ``center`` key; :func:`read_map` reads it back unchanged."""
    path = Path(path)
    image = path.with_suffix(".pgm")
    pixels = np.zeros(m.codes.shape, np.uint8)
    for code, value in PIXELS.items():
        pixels[m.codes == code] = value
    header = f"P5\n# {comment}\n{m.width} {m.height}\n255\n".encode()
    image.write_bytes(header + np.ascontiguousarray(pixels[::-1]).tobytes())
    meta = {
        "image": image.name,
        "resolution": m.resolution,
        "origin": [m.origin[0], m.origin[1], m.yaw],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
        "center": [m.center[0], m.center[1]],
    }
    path.write_text(yaml.safe_dump(meta, default_flow_style=None, sort_keys=False))
    return path
