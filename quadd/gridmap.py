"""ROS map_server occupancy maps (YAML + PGM): the format a ground robot's map comes in.

Follows map_server's rules: a pixel's occupancy probability is ``p = (255 − v) / 255`` (or
``v / 255`` with ``negate: 1``); ``p > occupied_thresh`` → occupied, ``p < free_thresh`` → free,
otherwise unknown (``mode: trinary``, the default). Row 0 of the image is the *top* of the map,
so image rows are flipped: cell ``[i, j]`` of :attr:`GridMap.occupancy` is at
``origin + R(yaw) · ((j + ½)·res, (i + ½)·res)``.

The YAML is read with a small parser of the flat ``key: value`` form map_server writes (PyYAML
is not a dependency for seven keys); anything else is refused with a clear error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

FREE, UNKNOWN, OCCUPIED = 0, -1, 100

#: The bundled default map (Yujin R&D office, BSD; see quadd/data/maps/ATTRIBUTION.md).
DEFAULT_MAP = "yujin_rnd_hokuyo.yaml"


class MapError(ValueError):
    """A map file that cannot be read; the message names the file and the problem."""


@dataclass(frozen=True)
class GridMap:
    """An occupancy grid.

    Attributes:
        occupancy: (H, W) int8, FREE 0 / UNKNOWN −1 / OCCUPIED 100; row 0 at the map's bottom
            (smallest y), column 0 at its left (smallest x).
        resolution_m: cell size [m].
        origin: (x_m, y_m, yaw_rad) of the lower-left corner of cell [0, 0] in the map frame.
        source: the YAML path it came from.
    """

    occupancy: np.ndarray
    resolution_m: float
    origin: tuple[float, float, float]
    source: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        h, w = self.occupancy.shape
        return int(h), int(w)

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) [m]."""
        h, w = self.shape
        return w * self.resolution_m, h * self.resolution_m

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) map-frame points [m] → (..., 2) float cell coordinates (col, row)."""
        ox, oy, yaw = self.origin
        d = np.asarray(xy, dtype=np.float64) - (ox, oy)
        c, s = math.cos(yaw), math.sin(yaw)
        u = (c * d[..., 0] + s * d[..., 1]) / self.resolution_m
        v = (-s * d[..., 0] + c * d[..., 1]) / self.resolution_m
        return np.stack([u, v], axis=-1)

    def cell_to_world(self, cells: np.ndarray) -> np.ndarray:
        """(..., 2) (col, row) cell indices → (..., 2) map-frame centres [m]."""
        ox, oy, yaw = self.origin
        cr = (np.asarray(cells, dtype=np.float64) + 0.5) * self.resolution_m
        c, s = math.cos(yaw), math.sin(yaw)
        x = ox + c * cr[..., 0] - s * cr[..., 1]
        y = oy + s * cr[..., 0] + c * cr[..., 1]
        return np.stack([x, y], axis=-1)

    def free_mask(self) -> np.ndarray:
        """(H, W) bool, True on free cells."""
        mask: np.ndarray = self.occupancy == FREE
        return mask

    def occupied_mask(self) -> np.ndarray:
        """(H, W) bool, True on occupied cells."""
        mask: np.ndarray = self.occupancy == OCCUPIED
        return mask


def _parse_yaml(text: str, path: str) -> dict[str, object]:
    out: dict[str, object] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if ":" not in line:
            raise MapError(f"{path}:{n}: expected 'key: value', got {raw!r}")
        key, value = (s.strip() for s in line.split(":", 1))
        if value.startswith("["):
            if not value.endswith("]"):
                raise MapError(f"{path}:{n}: unterminated list")
            try:
                out[key] = [float(v) for v in value[1:-1].split(",") if v.strip()]
            except ValueError:
                raise MapError(f"{path}:{n}: {key} must be a list of numbers") from None
        else:
            out[key] = value.strip("'\"")
    return out


def read_pgm(path: str | Path) -> np.ndarray:
    """A binary (P5) or ASCII (P2) PGM as (H, W) uint8/uint16, row 0 = the image's top."""
    data = Path(path).read_bytes()
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        start = pos
        while pos < len(data) and not data[pos : pos + 1].isspace():
            pos += 1
        tokens.append(data[start:pos])
    magic, w, h, maxval = tokens[0], int(tokens[1]), int(tokens[2]), int(tokens[3])
    if magic == b"P5":
        dtype = np.uint8 if maxval < 256 else np.dtype(">u2")
        body = data[pos + 1 :]
        n = w * h * np.dtype(dtype).itemsize
        if len(body) < n:
            raise MapError(f"{path}: truncated PGM ({len(body)} of {n} bytes)")
        return np.frombuffer(body[:n], dtype=dtype).reshape(h, w).astype(
            np.uint16 if maxval >= 256 else np.uint8)
    if magic == b"P2":
        vals = np.array(data[pos:].split(), dtype=np.int64)
        if vals.size < w * h:
            raise MapError(f"{path}: truncated PGM")
        return vals[: w * h].reshape(h, w).astype(np.uint16)
    raise MapError(f"{path}: not a PGM (magic {magic!r})")


def load_map(yaml_path: str | Path | None = None) -> GridMap:
    """Load a map_server YAML and its image; None → the bundled default map.

    Raises:
        MapError: unreadable file, missing key, or unsupported mode.
    """
    if yaml_path is None or str(yaml_path) == "":
        yaml_path = Path(str(resources.files("quadd.data.maps") / DEFAULT_MAP))
    yaml_path = Path(yaml_path)
    try:
        meta = _parse_yaml(yaml_path.read_text(encoding="utf-8"), str(yaml_path))
    except OSError as exc:
        raise MapError(f"{yaml_path}: cannot read: {exc.strerror}") from None
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise MapError(f"{yaml_path}: missing key {key!r}")
    mode = str(meta.get("mode", "trinary"))
    if mode not in ("trinary", "scale", "raw"):
        raise MapError(f"{yaml_path}: unsupported mode {mode!r}")
    origin = meta["origin"]
    if not isinstance(origin, list) or len(origin) != 3:
        raise MapError(f"{yaml_path}: origin must be [x, y, yaw]")
    res = float(meta["resolution"])  # type: ignore[arg-type]
    if not res > 0:
        raise MapError(f"{yaml_path}: resolution must be > 0")
    image = yaml_path.parent / str(meta["image"])
    try:
        img = read_pgm(image)
    except OSError as exc:
        raise MapError(f"{image}: cannot read: {exc.strerror}") from None
    negate = str(meta.get("negate", "0")) in ("1", "true", "True")
    occ_t = float(meta.get("occupied_thresh", 0.65))  # type: ignore[arg-type]
    free_t = float(meta.get("free_thresh", 0.196))  # type: ignore[arg-type]
    maxval = 255.0 if img.dtype == np.uint8 else float(max(int(img.max()), 1))
    if mode == "raw":
        grid = np.where(img > 100, UNKNOWN, img).astype(np.int8)
    else:
        p = (img.astype(np.float64) / maxval) if negate else (maxval - img) / maxval
        grid = np.full(img.shape, UNKNOWN, dtype=np.int8)
        grid[p > occ_t] = OCCUPIED
        grid[p < free_t] = FREE
    return GridMap(np.ascontiguousarray(grid[::-1]), res,
                   (float(origin[0]), float(origin[1]), float(origin[2])), str(yaml_path))
