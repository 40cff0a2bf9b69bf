"""LiDAR files: reading (``read_points``: ``.pcd`` or ``.bin``) and writing (``write_points``).

A point cloud is ``[N, 4]`` float32 (x, y, z, intensity) in the sensor frame. A missing or malformed
file raises :class:`~riskmm.data.vector_map.DataError` whose message starts with the file's path.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from riskmm.data.vector_map import DataError

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4"}
_PCD_TYPES.update({("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"})
_INTENSITY = ("intensity", "i", "reflectance")


def _pcd_header(p: str, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """The PCD header's fields (``{KEY: values}``) and the offset where the data starts."""
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        nl = raw.find(b"\n", pos)
        if nl < 0 or pos > 4096:
            raise DataError(f"{p}: corrupt PCD (no complete header)")
        line = raw[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
    return header, pos


def _pcd_count(p: str, header: dict[str, list[str]]) -> int:
    """Number of points the header promises (POINTS, which must equal WIDTH × HEIGHT)."""
    try:
        n = int(header["POINTS"][0]) if "POINTS" in header else None
        wh = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    except (KeyError, IndexError, ValueError):
        raise DataError(f"{p}: corrupt PCD header (WIDTH / HEIGHT / POINTS)") from None
    if n is not None and n != wh:
        raise DataError(f"{p}: corrupt PCD header: POINTS {n} != WIDTH x HEIGHT {wh}")
    return wh


def _pcd_binary(p: str, header: dict[str, list[str]], body: bytes, n: int) -> np.ndarray | None:
    """Uncompressed binary PCD in one ``np.frombuffer``; None for layouts left to pypcd4."""
    try:
        fields = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
    except (KeyError, ValueError):
        raise DataError(f"{p}: corrupt PCD header (FIELDS / SIZE / TYPE / COUNT)") from None
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise DataError(f"{p}: corrupt PCD header (FIELDS / SIZE / TYPE / COUNT lengths differ)")
    if len(set(fields)) != len(fields) or any(
        (t, z) not in _PCD_TYPES for t, z in zip(types, sizes, strict=True)
    ):
        return None
    dt = np.dtype(
        [
            (f, "<" + _PCD_TYPES[(t, z)], (c,)) if c > 1 else (f, "<" + _PCD_TYPES[(t, z)])
            for f, z, t, c in zip(fields, sizes, types, counts, strict=True)
        ]
    )
    if len(body) < n * dt.itemsize:
        raise DataError(
            f"{p}: truncated PCD: header promises {n} points ({n * dt.itemsize} bytes), "
            f"the data holds {len(body)} bytes"
        )
    if not {"x", "y", "z"} <= set(fields) or any(dt[f].shape for f in ("x", "y", "z")):
        raise DataError(f"{p}: PCD has fields {tuple(fields)}, needs x y z")
    rec = np.frombuffer(body, dtype=dt, count=n)
    out = np.zeros((n, 4), np.float32)
    for k, f in enumerate(("x", "y", "z")):
        out[:, k] = rec[f]
    inten = next((f for f in _INTENSITY if f in fields and not dt[f].shape), None)
    if inten is not None:
        out[:, 3] = rec[inten]
    return out


_PCD_HEAD = 8192


def _plain_xyzi(header: dict[str, list[str]]) -> bool:
    """Fields exactly x y z intensity, float32, one each."""
    return (
        header.get("FIELDS", [])[:3] == ["x", "y", "z"]
        and header.get("FIELDS", [])[3:] in (["intensity"], ["i"], ["reflectance"])
        and header.get("SIZE") == ["4"] * 4
        and header.get("TYPE") == ["F"] * 4
        and header.get("COUNT", ["1"] * 4) == ["1"] * 4
    )


def read_points(path: str | os.PathLike) -> np.ndarray:
    """Reads a LiDAR file into ``[N, 4]`` float32 (x, y, z, intensity) in the sensor frame.

    ``.pcd`` (binary: read directly after the header; ASCII and binary_compressed via pypcd4; a
    missing intensity field reads as 0) or ``.bin`` (raw float32 × 4). Non-finite points are kept
    (the voxeliser drops them). A PCD holding fewer points than its header's ``POINTS`` (=
    ``WIDTH × HEIGHT``) raises :class:`DataError` naming the file (a truncated file).
    """
    p = os.fspath(path)
    suffix = Path(p).suffix.lower()
    if not Path(p).is_file():
        raise DataError(f"{p}: LiDAR file not found")
    if suffix == ".bin":
        try:
            raw = np.fromfile(p, dtype=np.float32)
        except (OSError, ValueError) as e:
            raise DataError(f"{p}: cannot read LiDAR .bin ({e})") from None
        if raw.size % 4:
            raise DataError(f"{p}: LiDAR .bin holds {raw.size} float32, not a multiple of 4")
        return raw.reshape(-1, 4)
    if suffix != ".pcd":
        raise DataError(f"{p}: unknown LiDAR file type {suffix!r} (expected .pcd or .bin)")
    try:
        with open(p, "rb") as fh:
            raw = fh.read(_PCD_HEAD)  # the header (at most 4 KiB) and the start of the data
            header, start = _pcd_header(p, raw)
            n = _pcd_count(p, header)
            data = (header["DATA"] or [""])[0].lower()
            if data == "binary" and _plain_xyzi(header):
                # The usual layout (what riskmm synth writes): the data is the [N, 4] array,
                # read straight into it.
                fh.seek(start)
                out = np.fromfile(fh, dtype="<f4", count=4 * n)
                if out.size < 4 * n:
                    raise DataError(
                        f"{p}: truncated PCD: header promises {n} points ({16 * n} bytes), "
                        f"the data holds {4 * out.size} bytes"
                    )
                return out.reshape(n, 4).astype(np.float32, copy=False)
            if len(raw) == _PCD_HEAD:
                raw += fh.read()
    except OSError as e:
        raise DataError(f"{p}: cannot read PCD ({e.strerror or e})") from None
    if data == "binary":
        out = _pcd_binary(p, header, raw[start:], n)
        if out is not None:
            return out
    from pypcd4 import PointCloud  # only needed for ascii / binary_compressed PCDs

    try:
        pc = PointCloud.from_path(p)
        fields = tuple(pc.fields)
        if not {"x", "y", "z"} <= set(fields):
            raise DataError(f"{p}: PCD has fields {fields}, needs x y z")
        xyz = pc.numpy(("x", "y", "z")).astype(np.float32)
        inten = next((f for f in _INTENSITY if f in fields), None)
        if inten is None:
            i = np.zeros((len(xyz), 1), np.float32)
        else:
            i = pc.numpy((inten,)).astype(np.float32).reshape(-1, 1)
    except DataError:
        raise
    except Exception as e:  # pypcd4 raises assorted errors on corrupt files
        raise DataError(f"{p}: corrupt PCD ({type(e).__name__}: {e})") from None
    out = np.ascontiguousarray(np.concatenate([xyz.reshape(-1, 3), i], axis=1))
    if len(out) != n:
        raise DataError(
            f"{p}: truncated PCD: header promises {n} points, the data holds {len(out)}"
        )
    return out


def write_points(path: str | os.PathLike, points: np.ndarray, encoding: str = "binary") -> None:
    """Writes ``[N, 4]`` float32 (x, y, z, intensity) as ``.bin`` (raw) or ``.pcd`` with
    ``encoding`` in {"ascii", "binary", "binary_compressed"} (fields x y z intensity)."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 4))
    p = Path(os.fspath(path))
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.suffix.lower() == ".bin":
        pts.tofile(p)
        return
    from pypcd4 import Encoding, PointCloud

    PointCloud.from_xyzi_points(pts).save(p, encoding=Encoding(encoding))
