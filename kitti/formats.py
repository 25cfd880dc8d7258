"""KITTI object-detection file formats and folder layout.

Readers validate everything they parse and raise ``KittiFormatError`` naming the file, the 1-based
line and the field. Writers are atomic (temp file in the same folder, then ``os.replace``), so a
killed run never leaves a half-written file that a resumed run would take for a finished one.
"""
from __future__ import annotations

import math
import os
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from fileio.atomic import atomic_write_bytes
from kitti.geometry import Calibration

__all__ = [
    "KittiFormatError",
    "LabelRecord",
    "difficulty",
    "KITTI_CLASSES",
    "parse_label_line",
    "read_label",
    "format_label_line",
    "write_label",
    "read_calib",
    "read_calib_raw",
    "write_calib",
    "read_velodyne",
    "write_velodyne",
    "read_image",
    "write_image",
    "read_png_uint16",
    "write_png_uint16",
    "read_disparity_png",
    "write_disparity_png",
    "read_split",
    "write_split",
    "check_image_id",
    "KittiLayout",
    "StereoPairError",
    "read_stereo_pair",
]

PathLike = str | os.PathLike


class KittiFormatError(ValueError):
    """A KITTI file that does not parse: ``path``, ``line`` (1-based or None), ``field`` (or None).

    ``str()`` reads ``"<path>:<line>: field '<field>': <message>"`` (parts that are None left out).
    """

    def __init__(self, path: PathLike, message: str, *, line: int | None = None, field: str | None = None) -> None:
        self.path = str(path)
        self.line = line
        self.field = field
        self.message = message
        where = self.path if line is None else f"{self.path}:{line}"
        what = message if field is None else f"field '{field}': {message}"
        super().__init__(f"{where}: {what}")

    def __reduce__(self) -> tuple:  # keep it picklable across process-pool workers
        return (_rebuild_error, (type(self), self.path, self.message, self.line, self.field))


def _rebuild_error(cls: type, path: str, message: str, line: int | None, field: str | None) -> KittiFormatError:
    return cls(path, message, line=line, field=field)


class _FieldError(ValueError):
    """A bad value with the field it belongs to; the caller adds path and line."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"field '{field}': {message}")


def _read_text_lines(path: PathLike) -> list[str]:
    data = Path(path).read_bytes()  # FileNotFoundError names the path
    lines = data.split(b"\n")
    out = []
    for i, raw in enumerate(lines, start=1):
        try:
            out.append(raw.decode("utf-8"))
        except UnicodeDecodeError:
            raise KittiFormatError(path, "not UTF-8 text", line=i) from None
    return out


def _number(token: str, field: str) -> float:
    try:
        if "_" in token:  # float() accepts "1_0"; KITTI files never contain it
            raise ValueError
        x = float(token)
    except ValueError:
        raise _FieldError(field, f"expected a number, got {token!r}") from None
    if not math.isfinite(x):
        raise _FieldError(field, f"expected a finite number, got {token!r}")
    return x


# ---- labels -------------------------------------------------------------------------------------

KITTI_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")
_CLASS_BY_LOWER = {c.lower(): c for c in KITTI_CLASSES}

_LABEL_FIELDS = (
    "type", "truncated", "occluded", "alpha",
    "bbox.x1", "bbox.y1", "bbox.x2", "bbox.y2",
    "dimensions.h", "dimensions.w", "dimensions.l",
    "location.x", "location.y", "location.z",
    "rotation_y", "score",
)  # fmt: skip

# KITTI's difficulty levels: (min 2D height px, max occlusion, max truncation).
_DIFFICULTY = {"easy": (40.0, 0, 0.15), "moderate": (25.0, 1, 0.30), "hard": (25.0, 2, 0.50)}


@dataclass(frozen=True)
class LabelRecord:
    """One line of a KITTI label file (ground truth, or a detection when ``score`` is set).

    ``bbox`` is (x1, y1, x2, y2) in image_2 pixels, ``dimensions`` (h, w, l) and ``location``
    (x, y, z) the bottom centre in the rect camera frame, metres. DontCare lines carry KITTI's
    sentinels (-1 truncated/occluded/dims, -10 alpha/ry, -1000 location); detections may use -1
    for the unknown truncated and occluded. Construction validates and raises ``ValueError``
    naming the field.
    """

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    dimensions: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float
    score: float | None = None

    def __post_init__(self) -> None:
        if self.type not in KITTI_CLASSES:
            # The devkit compares class names case-insensitively ("car", "dontcare").
            canonical = _CLASS_BY_LOWER.get(str(self.type).lower())
            if canonical is None:
                raise _FieldError("type", f"unknown class {self.type!r}, expected one of {', '.join(KITTI_CLASSES)}")
            object.__setattr__(self, "type", canonical)
        set_ = object.__setattr__
        set_(self, "truncated", _finite(self.truncated, "truncated"))
        set_(self, "alpha", _finite(self.alpha, "alpha"))
        set_(self, "rotation_y", _finite(self.rotation_y, "rotation_y"))
        set_(self, "bbox", _tuple(self.bbox, 4, "bbox", ("x1", "y1", "x2", "y2")))
        set_(self, "dimensions", _tuple(self.dimensions, 3, "dimensions", ("h", "w", "l")))
        set_(self, "location", _tuple(self.location, 3, "location", ("x", "y", "z")))
        if self.score is not None:
            set_(self, "score", _finite(self.score, "score"))
        occ = self.occluded
        if isinstance(occ, float) and occ.is_integer():
            occ = int(occ)
        if not isinstance(occ, (int, np.integer)) or isinstance(occ, bool):
            raise _FieldError("occluded", f"expected an integer, got {self.occluded!r}")
        set_(self, "occluded", int(occ))

        # DontCare lines and detections (score set) legitimately carry -1 for unknown values.
        unknown_ok = self.type == "DontCare" or self.score is not None
        if not (0 <= self.occluded <= 3 or (unknown_ok and self.occluded == -1)):
            raise _FieldError("occluded", f"expected an integer in 0..3, got {self.occluded}")
        if not (0.0 <= self.truncated <= 1.0 or (unknown_ok and self.truncated == -1.0)):
            raise _FieldError("truncated", f"expected a value in [0, 1], got {self.truncated}")
        x1, y1, x2, y2 = self.bbox
        if x2 < x1:
            raise _FieldError("bbox.x2", f"x2 = {x2} is left of x1 = {x1}")
        if y2 < y1:
            raise _FieldError("bbox.y2", f"y2 = {y2} is above y1 = {y1}")
        # A 2D-only detection carries the DontCare sentinels for its 3D box (size -1, location -1000).
        two_d_only = self.score is not None and self.dimensions == (-1.0, -1.0, -1.0)
        if self.type != "DontCare" and not two_d_only:
            for name, value in zip(("h", "w", "l"), self.dimensions):
                if value < 0:
                    raise _FieldError(f"dimensions.{name}", f"expected a non-negative size, got {value}")

    @property
    def height_2d(self) -> float:
        """Height of the 2D box in pixels (KITTI's difficulty criterion)."""
        return self.bbox[3] - self.bbox[1]

    @property
    def is_dontcare(self) -> bool:
        return self.type == "DontCare"

    @property
    def difficulty(self) -> str | None:
        """``difficulty(self)``: "easy", "moderate", "hard" or None."""
        return difficulty(self)


def difficulty(rec: LabelRecord) -> str | None:
    """KITTI difficulty of a label: the easiest level it meets, "easy", "moderate" or "hard";
    None when it meets none (or is DontCare). The one place this is computed.

    Easy: 2D height > 40 px, fully visible (occluded 0), truncation <= 0.15; moderate: > 25 px,
    occluded <= 1, truncation <= 0.30; hard: > 25 px, occluded <= 2, truncation <= 0.50. The
    height test is strict, as in the official devkit (a box exactly 40 px high is not easy). KITTI's
    evaluation nests the levels: an easy object also counts for moderate and hard.
    """
    if rec.is_dontcare:
        return None
    for name, (min_h, max_occ, max_trunc) in _DIFFICULTY.items():
        if rec.height_2d > min_h and 0 <= rec.occluded <= max_occ and rec.truncated <= max_trunc:
            return name
    return None


def _finite(value: object, field: str) -> float:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise _FieldError(field, f"expected a number, got {value!r}") from None
    if not math.isfinite(x):
        raise _FieldError(field, f"expected a finite number, got {value!r}")
    return x


def _tuple(value: object, n: int, field: str, names: Sequence[str]) -> tuple[float, ...]:
    try:
        items = list(value)  # type: ignore[call-overload]
    except TypeError:
        raise _FieldError(field, f"expected {n} numbers, got {value!r}") from None
    if len(items) != n:
        raise _FieldError(field, f"expected {n} numbers, got {len(items)}")
    return tuple(_finite(v, f"{field}.{name}") for v, name in zip(items, names))


def parse_label_line(line: str, path: PathLike = "<label>", lineno: int | None = None) -> LabelRecord:
    """Parse one label line (15 fields, or 16 with a score)."""
    tokens = line.split()
    if len(tokens) < 15:
        missing = _LABEL_FIELDS[len(tokens)]
        msg = f"missing (line has {len(tokens)} fields, expected 15 or 16)"
        raise KittiFormatError(path, msg, line=lineno, field=missing)
    if len(tokens) > 16:
        msg = f"line has {len(tokens)} fields, expected 15 or 16"
        raise KittiFormatError(path, msg, line=lineno, field="<extra>")
    try:
        v = [_number(t, f) for t, f in zip(tokens[1:], _LABEL_FIELDS[1:])]
        if tokens[2].lstrip("+-").isdigit():
            occluded: int | float = int(tokens[2])
        elif v[1].is_integer():
            occluded = v[1]
        else:
            raise _FieldError("occluded", f"expected an integer, got {tokens[2]!r}")
        return LabelRecord(
            type=tokens[0],
            truncated=v[0],
            occluded=occluded,  # type: ignore[arg-type]
            alpha=v[2],
            bbox=(v[3], v[4], v[5], v[6]),
            dimensions=(v[7], v[8], v[9]),
            location=(v[10], v[11], v[12]),
            rotation_y=v[13],
            score=v[14] if len(v) == 15 else None,
        )
    except _FieldError as e:
        raise KittiFormatError(path, e.message, line=lineno, field=e.field) from None


def read_label(path: PathLike) -> list[LabelRecord]:
    """All records of a label file; blank lines are skipped, an empty file has no objects."""
    return [
        parse_label_line(line, path, i) for i, line in enumerate(_read_text_lines(path), start=1) if line.strip()
    ]


def format_label_line(rec: LabelRecord, precision: int = 2) -> str:
    """One line in KITTI's layout (``%.2f`` floats, integer occlusion, score last when set).

    ``precision=2`` matches KITTI (positions to 1 cm); a synthetic writer that wants its labels to
    round-trip passes more. The score keeps at least 4 decimals so detections do not tie in AP.
    """
    p = int(precision)
    vals = (rec.alpha, *rec.bbox, *rec.dimensions, *rec.location, rec.rotation_y)
    parts = [rec.type, f"{rec.truncated:.{p}f}", str(rec.occluded), *(f"{x:.{p}f}" for x in vals)]
    if rec.score is not None:
        parts.append(f"{rec.score:.{max(p, 4)}f}")
    return " ".join(parts)


def write_label(path: PathLike, records: Iterable[LabelRecord], precision: int = 2) -> None:
    """Write a label file atomically (no records -> an empty file, as KITTI has for empty frames)."""
    text = "".join(format_label_line(r, precision) + "\n" for r in records)
    atomic_write_bytes(path, text.encode("utf-8"))


# ---- calibration --------------------------------------------------------------------------------

# Key spellings found in the wild -> (canonical name, value count).
_CALIB_KEYS: dict[str, tuple[str, int]] = {
    "P0": ("P0", 12), "P1": ("P1", 12), "P2": ("P2", 12), "P3": ("P3", 12),
    "P_rect_00": ("P0", 12), "P_rect_01": ("P1", 12), "P_rect_02": ("P2", 12), "P_rect_03": ("P3", 12),
    "R0_rect": ("R0_rect", 9), "R_rect": ("R0_rect", 9), "R0": ("R0_rect", 9), "R_rect_00": ("R0_rect", 9),
    "Tr_velo_to_cam": ("Tr_velo_to_cam", 12), "Tr_velo_cam": ("Tr_velo_to_cam", 12),
    "Tr_imu_to_velo": ("Tr_imu_to_velo", 12), "Tr_imu_velo": ("Tr_imu_to_velo", 12),
}  # fmt: skip
_REQUIRED = ("P2", "P3", "R0_rect", "Tr_velo_to_cam")


def _parse_key_values(
    path: PathLike, keys: dict[str, tuple[str, int]]
) -> dict[str, tuple[np.ndarray, int]]:
    """Lines ``KEY: v v v`` (colon optional) for the known keys; others are ignored unparsed
    (raw KITTI files carry e.g. ``calib_time: 09-Jan-2012 13:57:47``)."""
    found: dict[str, tuple[np.ndarray, int]] = {}
    for i, line in enumerate(_read_text_lines(path), start=1):
        text = line.strip()
        if not text:
            continue
        if ":" in text.split(None, 1)[0]:
            key, _, rest = text.partition(":")
        else:
            key, _, rest = text.replace("\t", " ").partition(" ")
            rest = rest.strip().removeprefix(":")  # "P2 : v v v"
        key = key.strip()
        if key not in keys:
            continue
        name, count = keys[key]
        if name in found:
            raise KittiFormatError(path, f"given twice (first on line {found[name][1]})", line=i, field=name)
        tokens = rest.split()
        if len(tokens) != count:
            raise KittiFormatError(path, f"expected {count} values, got {len(tokens)}", line=i, field=name)
        try:
            values = np.array([_number(t, name) for t in tokens], dtype=np.float64)
        except _FieldError as e:
            raise KittiFormatError(path, e.message, line=i, field=e.field) from None
        found[name] = (values, i)
    return found


def _make_calibration(path: PathLike, found: dict[str, tuple[np.ndarray, int]]) -> Calibration:
    for name in _REQUIRED:
        if name not in found:
            raise KittiFormatError(path, "missing", field=name)
    shapes = {"R0_rect": (3, 3)}
    kwargs = {name: vals.reshape(shapes.get(name, (3, 4))) for name, (vals, _) in found.items()}
    try:
        return Calibration(**kwargs)
    except ValueError as e:
        # Not a syntax error but an inconsistent calibration (e.g. P3 left of P2): still name the file.
        names = ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam")
        field = next((n for n in names if f"Calibration.{n}" in str(e)), None)
        line = found[field][1] if field in found else None
        raise KittiFormatError(path, str(e), line=line, field=field) from None


def read_calib(path: PathLike) -> Calibration:
    """A KITTI object ``calib/<id>.txt``, parsed by key (``P0:``..``P3:``, ``R0_rect:``,
    ``Tr_velo_to_cam:``, their common variants, and raw KITTI's ``P_rect_0X``/``R_rect_00``)."""
    return _make_calibration(path, _parse_key_values(path, _CALIB_KEYS))


def read_calib_raw(cam_to_cam: PathLike, velo_to_cam: PathLike) -> Calibration:
    """Raw KITTI drive calibration: ``calib_cam_to_cam.txt`` plus ``calib_velo_to_cam.txt`` (R:, T:)."""
    found = _parse_key_values(cam_to_cam, _CALIB_KEYS)
    velo = _parse_key_values(velo_to_cam, {"R": ("R", 9), "T": ("T", 3)})
    for name in ("R", "T"):
        if name not in velo:
            raise KittiFormatError(velo_to_cam, "missing", field=name)
    tr = np.hstack([velo["R"][0].reshape(3, 3), velo["T"][0].reshape(3, 1)]).reshape(-1)
    found.setdefault("Tr_velo_to_cam", (tr, velo["R"][1]))
    return _make_calibration(cam_to_cam, found)


def _exact(x: float) -> str:
    # KITTI's own %.12e when it round-trips (always, for values read from KITTI), else 17 digits.
    s = f"{x:.12e}"
    return s if float(s) == x else f"{x:.16e}"


def write_calib(path: PathLike, calib: Calibration) -> None:
    """KITTI's seven-line layout, P0, P1, P2, P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo, exact.

    Tools that read calib files by line number need all seven lines, so absent matrices get
    placeholders: P0 = [K | 0] (the rect reference camera), P1 = P0, Tr_imu_to_velo = [I | 0].
    """
    K = calib.P2[:, :3]
    p0 = calib.P0 if calib.P0 is not None else np.hstack([K, np.zeros((3, 1))])
    p1 = calib.P1 if calib.P1 is not None else p0
    imu = calib.Tr_imu_to_velo if calib.Tr_imu_to_velo is not None else np.hstack([np.eye(3), np.zeros((3, 1))])
    rows = [
        ("P0", p0), ("P1", p1), ("P2", calib.P2), ("P3", calib.P3), ("R0_rect", calib.R0_rect),
        ("Tr_velo_to_cam", calib.Tr_velo_to_cam), ("Tr_imu_to_velo", imu),
    ]  # fmt: skip
    text = "".join(f"{key}: " + " ".join(_exact(float(v)) for v in np.ravel(m)) + "\n" for key, m in rows)
    atomic_write_bytes(path, text.encode("ascii"))


# ---- LiDAR --------------------------------------------------------------------------------------


def read_velodyne(path: PathLike) -> np.ndarray:
    """(N,4) float32 ``(x, y, z, reflectance)`` in the LiDAR frame from a KITTI ``.bin``."""
    data = Path(path).read_bytes()
    if len(data) % 16:
        msg = f"size {len(data)} bytes is not a multiple of 16 (4 float32 per point)"
        raise KittiFormatError(path, msg)
    pts = np.frombuffer(data, dtype="<f4").reshape(-1, 4).copy()
    if not np.all(np.isfinite(pts)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(pts), axis=1))[0])
        raise KittiFormatError(path, "NaN or inf value", field=f"point[{bad}]")
    return pts


def write_velodyne(path: PathLike, pts: np.ndarray) -> None:
    """Write (N,4) points (x, y, z, reflectance) as little-endian float32."""
    a = np.asarray(pts)
    if a.ndim != 2 or a.shape[1] != 4:
        raise ValueError(f"velodyne points must have shape (N, 4) (x, y, z, reflectance), got {a.shape}")
    atomic_write_bytes(path, np.ascontiguousarray(a, dtype="<f4").tobytes())


# ---- images -------------------------------------------------------------------------------------

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _check_png(path: PathLike, data: bytes) -> None:
    """Walk the PNG chunks up to IEND, checking CRCs: cv2 can silently decode a truncated file
    into a partly grey image, so truncation and corruption must be caught before decoding."""
    pos = len(_PNG_SIGNATURE)
    while True:
        if pos + 8 > len(data):
            raise KittiFormatError(path, f"truncated PNG: file ends at byte {len(data)} before IEND")
        length, ctype = struct.unpack(">I4s", data[pos : pos + 8])
        end = pos + 12 + length
        if end > len(data):
            raise KittiFormatError(path, f"truncated PNG: chunk {ctype!r} runs past the end of the file")
        (crc,) = struct.unpack(">I", data[end - 4 : end])
        if zlib.crc32(data[pos + 4 : end - 4]) != crc:
            raise KittiFormatError(path, f"corrupt PNG: bad CRC in chunk {ctype!r} at byte {pos}")
        if ctype == b"IEND":
            return
        pos = end


def _decode(path: PathLike, flags: int) -> np.ndarray:
    data = Path(path).read_bytes()  # FileNotFoundError names the path
    if data.startswith(_PNG_SIGNATURE):
        _check_png(path, data)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if img is None:
        raise KittiFormatError(path, "not a decodable image")
    return img


def read_image(path: PathLike) -> np.ndarray:
    """HxWx3 uint8 RGB (8-bit, colour; grey images are expanded, alpha dropped)."""
    return cv2.cvtColor(_decode(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _encode_png(path: PathLike, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"could not encode {path} as PNG")
    atomic_write_bytes(path, buf.tobytes())


def write_image(path: PathLike, rgb: np.ndarray) -> None:
    """Write an HxWx3 uint8 RGB (or HxW grey) image as PNG, atomically."""
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"write_image needs HxWx3 or HxW uint8, got {a.dtype} {a.shape}")
    _encode_png(path, a if a.ndim == 2 else cv2.cvtColor(a, cv2.COLOR_RGB2BGR))


def read_png_uint16(path: PathLike) -> np.ndarray:
    """HxW uint16 from a 16-bit single-channel PNG (instance maps, KITTI disparity maps)."""
    img = _decode(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint16 or img.ndim != 2:
        channels = 1 if img.ndim == 2 else img.shape[2]
        msg = f"expected a 16-bit single-channel PNG, got {img.dtype} with {channels} channels"
        raise KittiFormatError(path, msg)
    return img


def write_png_uint16(path: PathLike, arr: np.ndarray) -> None:
    """Write an HxW integer array with values in 0..65535 as a 16-bit PNG, atomically."""
    a = np.asarray(arr)
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"write_png_uint16 needs an HxW integer array, got {a.dtype} {a.shape}")
    if a.size and (a.min() < 0 or a.max() > 65535):
        raise ValueError(f"write_png_uint16 values must lie in 0..65535, got {a.min()}..{a.max()}")
    _encode_png(path, a.astype(np.uint16))


def read_disparity_png(path: PathLike) -> np.ndarray:
    """KITTI disparity map: float32 pixels ``value / 256``; 0 means no measurement."""
    return read_png_uint16(path).astype(np.float32) / 256.0


def write_disparity_png(path: PathLike, disp: np.ndarray) -> None:
    """Store a disparity map in KITTI's scale (``round(d * 256)``, 0 invalid); non-positive or
    NaN disparities become 0, values must be below 256 px."""
    d = np.asarray(disp, dtype=np.float64)
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    if d.size and d.max() * 256.0 > 65535:
        raise ValueError(f"disparity {d.max()} px exceeds KITTI's 16-bit range (< 256 px)")
    write_png_uint16(path, np.round(d * 256.0).astype(np.uint16))


# ---- splits and layout --------------------------------------------------------------------------

_ID = re.compile(r"^\d{6}$")


def check_image_id(image_id: str) -> str:
    """Return ``image_id`` if it is a six-digit string, else raise ValueError."""
    if not isinstance(image_id, str) or not _ID.match(image_id):
        raise ValueError(f"image ids are six-digit strings like '000042', got {image_id!r}")
    return image_id


def read_split(path: PathLike) -> list[str]:
    """Ids of an ImageSets file (one per line, blank lines skipped, no duplicates)."""
    ids: list[str] = []
    seen: dict[str, int] = {}
    for i, line in enumerate(_read_text_lines(path), start=1):
        token = line.strip()
        if not token:
            continue
        if not _ID.match(token):
            raise KittiFormatError(path, f"expected a six-digit id, got {token!r}", line=i, field="id")
        if token in seen:
            raise KittiFormatError(path, f"duplicate id {token} (first on line {seen[token]})", line=i, field="id")
        seen[token] = i
        ids.append(token)
    return ids


def write_split(path: PathLike, ids: Iterable[str]) -> None:
    ids = [check_image_id(i) for i in ids]
    if len(set(ids)) != len(ids):
        raise ValueError("split ids must be unique")
    atomic_write_bytes(path, "".join(i + "\n" for i in ids).encode("ascii"))


@dataclass(frozen=True)
class KittiLayout:
    """Paths of a KITTI object dataset: ``root/<split>/{image_2,image_3,calib,label_2,velodyne}``
    and ``root/ImageSets/<name>.txt``. Extra folders (``disp_gt_2``, ``instance_2``) via ``file``."""

    root: Path
    split: str = "training"

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def split_dir(self) -> Path:
        return self.root / self.split

    def folder(self, name: str) -> Path:
        return self.split_dir / name

    def file(self, folder: str, image_id: str, ext: str) -> Path:
        """``root/<split>/<folder>/<id>.<ext>``."""
        return self.split_dir / folder / f"{check_image_id(image_id)}.{ext.lstrip('.')}"

    def image_2(self, image_id: str) -> Path:
        return self.file("image_2", image_id, "png")

    def image_3(self, image_id: str) -> Path:
        return self.file("image_3", image_id, "png")

    def calib(self, image_id: str) -> Path:
        return self.file("calib", image_id, "txt")

    def label_2(self, image_id: str) -> Path:
        return self.file("label_2", image_id, "txt")

    def velodyne(self, image_id: str) -> Path:
        return self.file("velodyne", image_id, "bin")

    def split_file(self, name: str) -> Path:
        return self.root / "ImageSets" / f"{name}.txt"

    def ids(self) -> list[str]:
        """Sorted ids of the PNGs in image_2 (empty when the folder is absent)."""
        folder = self.folder("image_2")
        if not folder.is_dir():
            return []
        return sorted(p.stem for p in folder.glob("*.png") if _ID.match(p.stem))


def read_velodyne_finite(path: PathLike) -> tuple[np.ndarray, int]:
    """(N, 3) LiDAR-frame xyz of a velodyne .bin without its non-finite rows, and how many were
    dropped: a NaN or inf return is one bad point, not a reason to lose every instance of the frame
    (``read_velodyne`` refuses the file). A file of the wrong size still raises KittiFormatError."""
    try:
        return read_velodyne(path)[:, :3], 0
    except KittiFormatError as err:
        if not (err.field or "").startswith("point["):
            raise
    pts = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    finite = np.all(np.isfinite(pts), axis=1)
    return pts[finite, :3], int(np.sum(~finite))


class StereoPairError(ValueError):
    """A frame whose stereo pair cannot be used: ``status`` (``no_right_image``, ``size_mismatch``,
    ``unreadable``) for a stage's frames table, and a message naming the file."""

    def __init__(self, status: str, message: str) -> None:
        super().__init__(message)
        self.status = status


def read_stereo_pair(layout: KittiLayout, image_id: str) -> tuple[np.ndarray, np.ndarray]:
    """The frame's ``image_2`` and ``image_3`` (HxWx3 uint8 each, of one size), or StereoPairError."""
    left_path, right_path = layout.image_2(image_id), layout.image_3(image_id)
    if not right_path.exists():
        raise StereoPairError("no_right_image", f"{right_path}: no right image")
    try:
        left, right = read_image(left_path), read_image(right_path)
    except (KittiFormatError, OSError) as err:
        raise StereoPairError("unreadable", str(err)) from err
    if left.shape != right.shape:
        raise StereoPairError("size_mismatch", f"{left_path} is {left.shape[1]}x{left.shape[0]}, "
                                               f"{right_path} {right.shape[1]}x{right.shape[0]}")
    return left, right
