"""Input photos: validate by fully decoding, drop byte-identical copies, read EXIF GPS.

pycolmap accepts truncated JPEGs (and matches them), keys images by name only and says nothing
about duplicates, so every photo is checked here before any SfM work."""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from orchard_yield.errors import InputError
from orchard_yield.runtime.files import hash_file

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp"}
GPS_SIDECAR = "gps.csv"  # optional name,lat,lon,alt per image (for photos without EXIF GPS)
MIN_SIDE = 64


@dataclass
class Photo:
    name: str  # file name inside the images folder (the COLMAP image name)
    path: Path
    hash: str
    width: int
    height: int
    gps: tuple[float, float, float] | None = None  # (lat, lon, alt) WGS84 degrees, metres
    gps_error: float | None = None  # the receiver's stated horizontal error, metres (None: not stated)
    gps_error_source: str | None = None  # EXIF GPSHPositioningError, DJI XMP RtkStdLat/Lon, ...
    relative_altitude: float | None = None  # DJI XMP RelativeAltitude: metres above the take-off point
    gimbal_pitch: float | None = None  # DJI XMP GimbalPitchDegree: -90 looks straight down (nadir)


@dataclass
class PhotoSet:
    folder: Path
    photos: list[Photo] = field(default_factory=list)
    left_out: list[dict[str, str]] = field(default_factory=list)  # {"name", "reason"}

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.photos]

    @property
    def with_gps(self) -> int:
        return sum(p.gps is not None for p in self.photos)


def _rational(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        num, den = v
        return float(num) / float(den)


def read_gps(img) -> tuple[float, float, float] | None:
    """(lat, lon, alt) from a PIL image's EXIF GPS IFD, or None."""
    try:
        gps = img.getexif().get_ifd(0x8825)
    except Exception:  # noqa: BLE001 - malformed EXIF means "no GPS", never a failure
        return None
    if not gps or 2 not in gps or 4 not in gps:
        return None
    try:
        lat = sum(_rational(x) / 60**i for i, x in enumerate(gps[2]))
        lon = sum(_rational(x) / 60**i for i, x in enumerate(gps[4]))
        if str(gps.get(1, "N")).upper().startswith("S"):
            lat = -lat
        if str(gps.get(3, "E")).upper().startswith("W"):
            lon = -lon
        alt = _rational(gps[6]) if 6 in gps else 0.0
        if gps.get(5) in (1, b"\x01"):
            alt = -alt
    except (TypeError, ValueError, ZeroDivisionError, IndexError):
        return None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180) or (lat == 0 and lon == 0):
        return None
    return (lat, lon, alt)


# horizontal accuracy fields in XMP, as OpenDroneMap reads them: DJI RTK standard deviations (m) and the
# MicaSense/Sentera camera's stated accuracy (m)
_XMP_ERRORS = (("drone-dji:RtkStdLat", "drone-dji:RtkStdLon"), ("Camera:GPSXYAccuracy",), ("GPSXYAccuracy",))


def _xmp_value(xmp: str, key: str) -> float | None:
    # an attribute (key="1.2") or an element (<key>1.2</key>): a regex, since PIL's getxmp needs defusedxml
    m = re.search(rf'{re.escape(key)}\s*=\s*"([^"]*)"', xmp) or re.search(rf"<{re.escape(key)}>([^<]*)<", xmp)
    if not m:
        return None
    try:
        v = float(m.group(1).strip())
    except ValueError:
        return None
    return v if math.isfinite(v) and v >= 0 else None


def _xmp_signed(xmp: str, key: str) -> float | None:
    m = re.search(rf'{re.escape(key)}\s*=\s*"([^"]*)"', xmp) or re.search(rf"<{re.escape(key)}>([^<]*)<", xmp)
    try:
        v = float(m.group(1).strip()) if m else math.nan
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def read_xmp(path: Path) -> str | None:
    """The XMP packet of a JPEG (it sits in an APP1 segment near the start), or None."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 18)
    a, b = head.find(b"<x:xmpmeta"), head.find(b"</x:xmpmeta>")
    return head[a:b].decode("utf-8", errors="replace") if a >= 0 and b > a else None


NADIR_PITCH = -80.0  # a gimbal pitched this far down or further counts as a nadir view


def read_dji(xmp: str | None) -> tuple[float | None, float | None]:
    """(relative altitude m, gimbal pitch degrees) from DJI's XMP (drone-dji:...), each None when absent."""
    if not xmp:
        return None, None
    pitch = _xmp_signed(xmp, "drone-dji:GimbalPitchDegree")
    return _xmp_signed(xmp, "drone-dji:RelativeAltitude"), pitch if pitch is None or -180 <= pitch <= 180 else None


def read_gps_error(img, path: Path | None = None) -> tuple[float | None, str | None]:
    """(stated horizontal GPS error in metres, where it was read) from EXIF GPSHPositioningError or the
    XMP accuracy fields of DJI (RTK) and multispectral cameras; (None, None) when the photo states none."""
    try:
        gps = img.getexif().get_ifd(0x8825)
        if gps and 31 in gps:
            v = _rational(gps[31])
            if math.isfinite(v) and v >= 0:
                return v, "EXIF GPSHPositioningError"
    except Exception:  # noqa: BLE001 - malformed EXIF means "not stated"
        pass
    xmp = read_xmp(path) if path is not None else None
    if xmp:
        for keys in _XMP_ERRORS:
            vals = [_xmp_value(xmp, k) for k in keys]
            if all(v is not None for v in vals):
                return max(vals), "XMP " + "/".join(keys)
    return None, None


def read_gps_sidecar(path: Path) -> dict[str, tuple[tuple[float, float, float], float | None]]:
    """``name,lat,lon,alt[,h_error]`` rows (header required) of a GPS sidecar CSV; {} when absent.
    ``h_error``: the stated horizontal error in metres (optional)."""
    import csv

    if not path.exists():
        return {}
    out = {}
    with open(path, newline="") as fh:
        for k, row in enumerate(csv.DictReader(fh)):
            try:
                err = row.get("h_error")
                out[row["name"].strip()] = ((float(row["lat"]), float(row["lon"]), float(row.get("alt") or 0.0)),
                                            float(err) if err not in (None, "") else None)  # fmt: skip
            except (KeyError, TypeError, ValueError):
                raise InputError(f"{path} row {k + 2} is not name,lat,lon,alt[,h_error]",
                                 "fix or remove the GPS file") from None  # fmt: skip
    return out


def check_photo(path: Path) -> tuple[int, int, tuple[float, float, float] | None, tuple[float | None, str | None],
                                     tuple[float | None, float | None]]:  # fmt: skip
    """Decode the whole image (a truncated or corrupt file raises ``ValueError`` with the reason):
    (width, height, GPS or None, (stated GPS error, its source), (DJI relative altitude, gimbal pitch))."""
    from PIL import Image, UnidentifiedImageError

    err: tuple[float | None, str | None] = (None, None)
    try:
        with Image.open(path) as img:
            gps = read_gps(img)
            if gps is not None:
                err = read_gps_error(img, path)
            img.load()  # full decode: PIL raises on truncated data (LOAD_TRUNCATED_IMAGES is off)
            w, h = img.size
    except UnidentifiedImageError:
        raise ValueError("not a readable image") from None
    except (OSError, SyntaxError, Image.DecompressionBombError) as exc:
        msg = str(exc) or type(exc).__name__
        raise ValueError("corrupt or truncated: " + msg.split("\n")[0][:80]) from None
    if min(w, h) < MIN_SIDE:
        raise ValueError(f"too small ({w}×{h} px)")
    return w, h, gps, err, read_dji(read_xmp(path))


def scan_photos(folder: str | os.PathLike, min_images: int = 3, hasher=None) -> PhotoSet:
    """Valid, unique photos of ``folder`` (sorted by name) and what was left out, by name, with why."""
    folder = Path(folder).expanduser().absolute()
    if not folder.exists():
        raise InputError(f"images folder {folder} does not exist", "check the path")
    if not folder.is_dir():
        raise InputError(f"{folder} is not a folder", "pass the folder that holds the photos")
    entries = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".") and p.name != GPS_SIDECAR)
    if not entries:
        raise InputError(f"images folder {folder} is empty", "copy the flight's photos into it")
    hasher = hasher or hash_file
    out = PhotoSet(folder)
    seen: dict[str, str] = {}
    for p in entries:
        if p.suffix.lower() not in IMAGE_EXTS:
            out.left_out.append({"name": p.name, "reason": f"not an image file ({p.suffix or 'no extension'})"})
            continue
        if p.stat().st_size == 0:
            out.left_out.append({"name": p.name, "reason": "empty file (0 bytes)"})
            continue
        try:
            w, h, gps, (gerr, gsrc), (rel_alt, pitch) = check_photo(p)
        except ValueError as exc:
            out.left_out.append({"name": p.name, "reason": str(exc)})
            continue
        h_ = hasher(p)
        if h_ in seen:
            out.left_out.append({"name": p.name, "reason": f"byte-identical copy of {seen[h_]}"})
            continue
        seen[h_] = p.name
        out.photos.append(Photo(p.name, p, h_, w, h, gps, gerr, gsrc, rel_alt, pitch))
    sidecar = read_gps_sidecar(folder / GPS_SIDECAR)
    for ph in out.photos:
        if ph.gps is None and ph.name in sidecar:
            ph.gps, ph.gps_error = sidecar[ph.name]
            ph.gps_error_source = None if ph.gps_error is None else f"{GPS_SIDECAR} h_error"
    if len(out.photos) < min_images:
        why = "; ".join(f"{r['name']}: {r['reason']}" for r in out.left_out[:5])
        raise InputError(
            f"{folder} has {len(out.photos)} usable photo(s), at least {min_images} are needed"
            + (f" (left out: {why}{' …' if len(out.left_out) > 5 else ''})" if why else ""),
            "add overlapping photos of the block",
        )
    return out
