"""map_server files (PGM + YAML) and a PNG of the map with a trajectory drawn over it.

map_server's trinary convention: occupied 0 (black), free 254 (white), unknown 205 (grey);
the PGM's first row is the map's top (largest y), so rows are flipped from the ROS grid.
The YAML gives resolution, origin (the lower-left corner) and the thresholds that read the
PGM back (occupied_thresh 0.65, free_thresh 0.196, negate 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import yaml

from robotd.arrays import FloatArray, Int8Array

OCCUPIED_PGM, FREE_PGM, UNKNOWN_PGM = 0, 254, 205


@dataclass(frozen=True, slots=True)
class MapServerMap:
    """A map as map_server's files hold it: ROS-convention int8 cells (rows along +y), the
    resolution and the lower-left origin (x, y, θ). Not :class:`robotd.merge.grid.GridMap`,
    the merge's cell codes about a scene centre."""

    data: Int8Array
    resolution: float
    origin: tuple[float, float, float]


def to_pgm_pixels(data: Int8Array) -> npt.NDArray[np.uint8]:
    """ROS int8 cells to map_server trinary pixels, top row first."""
    px = np.full(data.shape, UNKNOWN_PGM, np.uint8)
    px[data == 0] = FREE_PGM
    px[data >= 65] = OCCUPIED_PGM
    px[(data > 0) & (data < 65)] = FREE_PGM
    return np.ascontiguousarray(px[::-1])


def write_map(
    grid: MapServerMap, stem: Path, center: tuple[float, float] | None = None
) -> tuple[Path, Path]:
    """Write ``stem.pgm`` (binary P5) and ``stem.yaml``; returns both paths. ``center`` (the
    scene centre, map frame) goes in the YAML as ``center: [x, y]``, which ``robotd merge``
    reads (§3.3)."""
    pgm, yml = stem.with_suffix(".pgm"), stem.with_suffix(".yaml")
    px = to_pgm_pixels(grid.data)
    h, w = px.shape
    with pgm.open("wb") as f:
        f.write(f"P5\n# robotd slam\n{w} {h}\n255\n".encode("ascii"))
        f.write(px.tobytes())
    meta = {
        "image": pgm.name,
        "resolution": float(grid.resolution),
        "origin": [float(v) for v in grid.origin],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    if center is not None:
        meta["center"] = [float(center[0]), float(center[1])]
    yml.write_text(yaml.safe_dump(meta, sort_keys=False))
    return pgm, yml


class MapFormatError(ValueError):
    pass


def _read_pgm(path: Path) -> npt.NDArray[np.uint8]:
    raw = path.read_bytes()
    fields: list[bytes] = []
    pos = 0
    while len(fields) < 4:
        while pos < len(raw) and raw[pos : pos + 1].isspace():
            pos += 1
        if raw[pos : pos + 1] == b"#":
            pos = raw.index(b"\n", pos) + 1
            continue
        end = pos
        while end < len(raw) and not raw[end : end + 1].isspace():
            end += 1
        if end == pos:
            raise MapFormatError(f"{path}: truncated PGM header")
        fields.append(raw[pos:end])
        pos = end
    if fields[0] != b"P5" or fields[3] != b"255":
        raise MapFormatError(f"{path}: only 8-bit binary PGM (P5) is supported")
    w, h = int(fields[1]), int(fields[2])
    pixels = np.frombuffer(raw, np.uint8, count=w * h, offset=pos + 1)
    return pixels.reshape(h, w)


def read_map(yaml_path: Path) -> MapServerMap:
    """Read a map_server YAML + PGM back into a ROS int8 grid (trinary)."""
    meta = yaml.safe_load(yaml_path.read_text())
    if not isinstance(meta, dict) or not {"image", "resolution", "origin"} <= meta.keys():
        raise MapFormatError(f"{yaml_path}: not a map_server YAML")
    px = _read_pgm(yaml_path.parent / str(meta["image"])).astype(np.float64)
    occ = (255.0 - px) / 255.0 if not meta.get("negate", 0) else px / 255.0
    data = np.full(px.shape, -1, np.int8)
    data[occ > float(meta.get("occupied_thresh", 0.65))] = 100
    data[occ < float(meta.get("free_thresh", 0.196))] = 0
    ox, oy, oth = (float(v) for v in meta["origin"])
    return MapServerMap(np.ascontiguousarray(data[::-1]), float(meta["resolution"]), (ox, oy, oth))


def write_png(
    grid: MapServerMap, trajectory: FloatArray, path: Path, reference: FloatArray | None = None
) -> None:
    """The map in map_server greys with the trajectory in red (and a reference in green)."""
    from PIL import Image, ImageDraw

    px = to_pgm_pixels(grid.data)
    img = Image.fromarray(px, mode="L").convert("RGB")
    draw = ImageDraw.Draw(img)
    h = px.shape[0]

    def to_px(xy: FloatArray) -> list[tuple[float, float]]:
        cols = (xy[:, 0] - grid.origin[0]) / grid.resolution
        rows = h - 1 - (xy[:, 1] - grid.origin[1]) / grid.resolution
        return list(zip(cols.tolist(), rows.tolist(), strict=True))

    if reference is not None and len(reference) > 1:
        draw.line(to_px(reference[:, :2]), fill=(0, 160, 0), width=1)
    if len(trajectory) > 1:
        draw.line(to_px(trajectory[:, :2]), fill=(220, 0, 0), width=1)
    img.save(path)
