"""ROS map_server occupancy maps (YAML + PGM): the format a ground robot's map comes in.

Follows map_server's rules: a pixel's occupancy probability is ``p = (maxval − v) / maxval``
(or ``v / maxval`` with ``negate: 1``; maxval is the PGM header's, 255 for an 8-bit map);
``p > occupied_thresh`` → occupied, ``p < free_thresh`` → free, otherwise unknown
(``mode: trinary``, the default). Row 0 of the image is the *top* of the map, so image rows are
flipped: cell ``[i, j]`` of :attr:`GridMap.occupancy` is at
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
#: The largest PGM maxval (netpbm: two bytes per pixel above 255).
PGM_MAXVAL = 65535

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


def _pgm_header(data: bytes, path: str | Path) -> tuple[bytes, int, int, int, int]:
    """(magic, width, height, maxval, offset of the pixel data) of the PGM bytes ``data``.

    Raises:
        MapError: a header cut short, a field that is not a number, or a value out of range
            (width and height ≥ 1, maxval 1 … 65535, as netpbm defines them).
    """
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if pos >= len(data):
            raise MapError(f"{path}: truncated PGM header ({len(tokens)} of 4 fields)")
        if data[pos : pos + 1] == b"#":
            end = data.find(b"\n", pos)
            if end < 0:
                raise MapError(f"{path}: truncated PGM header (in a comment)")
            pos = end + 1
            continue
        start = pos
        while pos < len(data) and not data[pos : pos + 1].isspace():
            pos += 1
        tokens.append(data[start:pos])
    magic = tokens[0]
    if magic not in (b"P2", b"P5"):
        raise MapError(f"{path}: not a PGM (magic {magic!r})")
    try:
        w, h, maxval = (int(t) for t in tokens[1:])
    except ValueError:
        raise MapError(f"{path}: PGM header {b' '.join(tokens[1:])!r}: width, height and "
                       "maxval must be whole numbers") from None
    if w < 1 or h < 1:
        raise MapError(f"{path}: PGM of {w} × {h} pixels: need at least 1 × 1")
    if not 1 <= maxval <= PGM_MAXVAL:
        raise MapError(f"{path}: PGM maxval {maxval}: must be 1 … {PGM_MAXVAL}")
    return magic, w, h, maxval, pos


def read_pgm(path: str | Path) -> tuple[np.ndarray, int]:
    """A binary (P5) or ASCII (P2) PGM: ((H, W) uint8 or uint16 pixels with row 0 the image's
    top, the header's maxval).

    Raises:
        MapError: not a P2/P5 PGM, a bad or truncated header, fewer pixels than the header
            says, or a pixel above maxval.
        OSError: the file cannot be read.
    """
    data = Path(path).read_bytes()
    magic, w, h, maxval, pos = _pgm_header(data, path)
    if magic == b"P5":
        dtype = np.dtype(np.uint8) if maxval < 256 else np.dtype(">u2")
        body = data[pos + 1 :]
        n = w * h * dtype.itemsize
        if len(body) < n:
            raise MapError(f"{path}: truncated PGM ({len(body)} of {n} bytes)")
        img = np.frombuffer(body[:n], dtype=dtype).reshape(h, w).astype(
            np.uint16 if maxval >= 256 else np.uint8)
    else:
        try:
            vals = np.array(data[pos:].split(), dtype=np.int64)
        except ValueError:
            raise MapError(f"{path}: P2 PGM with a pixel that is not a whole number") from None
        if vals.size < w * h:
            raise MapError(f"{path}: truncated PGM ({vals.size} of {w * h} pixels)")
        if vals.size and int(vals.min()) < 0:
            raise MapError(f"{path}: P2 PGM with a negative pixel")
        img = vals[: w * h].reshape(h, w).clip(max=PGM_MAXVAL + 1).astype(np.uint16)
    if int(img.max()) > maxval:
        raise MapError(f"{path}: PGM pixel {int(img.max())} above its maxval {maxval}")
    return img, maxval


def _number(meta: dict[str, object], key: str, default: float | None,
            yaml_path: Path) -> float:
    """The finite number under ``key`` of the map YAML (``default`` when absent)."""
    raw = meta.get(key, default)
    try:
        value = float(raw)  # type: ignore[arg-type]  # a str or the float default
    except (TypeError, ValueError):
        raise MapError(f"{yaml_path}: {key}: expected a number, got {raw!r}") from None
    if not math.isfinite(value):
        raise MapError(f"{yaml_path}: {key}: expected a finite number, got {raw!r}")
    return value


def load_map(yaml_path: str | Path | None = None) -> GridMap:
    """Load a map_server YAML and its image; None → the bundled default map.

    Raises:
        MapError: an unreadable or non-UTF-8 file, a missing key, a value that is not a
            finite number or out of range (``resolution`` ≤ 0, thresholds outside
            0 ≤ free ≤ occupied ≤ 1), an unsupported mode, or a bad image (the file and the
            key named).
    """
    if yaml_path is None or str(yaml_path) == "":
        yaml_path = Path(str(resources.files("quadd.data.maps") / DEFAULT_MAP))
    yaml_path = Path(yaml_path)
    try:
        meta = _parse_yaml(yaml_path.read_text(encoding="utf-8"), str(yaml_path))
    except OSError as exc:
        raise MapError(f"{yaml_path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise MapError(f"{yaml_path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at "
                       f"offset {exc.start})") from None
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise MapError(f"{yaml_path}: missing key {key!r}")
    mode = str(meta.get("mode", "trinary"))
    if mode not in ("trinary", "scale", "raw"):
        raise MapError(f"{yaml_path}: mode: unsupported {mode!r} (trinary, scale, raw)")
    origin = meta["origin"]
    if not isinstance(origin, list) or len(origin) != 3:
        raise MapError(f"{yaml_path}: origin must be [x, y, yaw]")
    if not all(math.isfinite(v) for v in origin):
        raise MapError(f"{yaml_path}: origin: expected finite numbers, got {origin}")
    res = _number(meta, "resolution", None, yaml_path)
    if not res > 0:
        raise MapError(f"{yaml_path}: resolution must be > 0")
    negate = str(meta.get("negate", "0")) in ("1", "true", "True")
    occ_t = _number(meta, "occupied_thresh", 0.65, yaml_path)
    free_t = _number(meta, "free_thresh", 0.196, yaml_path)
    if not 0.0 <= free_t <= occ_t <= 1.0:
        raise MapError(f"{yaml_path}: free_thresh {free_t} and occupied_thresh {occ_t}: need "
                       "0 ≤ free_thresh ≤ occupied_thresh ≤ 1")
    image = yaml_path.parent / str(meta["image"])
    try:
        img, maxval = read_pgm(image)
    except OSError as exc:
        raise MapError(f"{yaml_path}: image {image}: cannot read: {exc.strerror}") from None
    if mode == "raw":
        grid = np.where(img > 100, UNKNOWN, img).astype(np.int8)
    else:
        p = (img.astype(np.float64) / maxval) if negate else (maxval - img) / maxval
        grid = np.full(img.shape, UNKNOWN, dtype=np.int8)
        grid[p > occ_t] = OCCUPIED
        grid[p < free_t] = FREE
    return GridMap(np.ascontiguousarray(grid[::-1]), res,
                   (float(origin[0]), float(origin[1]), float(origin[2])), str(yaml_path))
