"""
Point cloud, mesh and transform files: PLY, PCD, XYZ/CSV/TXT, KITTI .bin, OBJ, STL.

PLY goes through ``plyfile``; the other formats are parsed here. Every reader drops points
with NaN/inf coordinates (``Cloud.dropped`` counts them and a warning says so), raises
``FileNotFoundError`` for a missing file and :class:`~rangereg_ros.core.types.FileFormatError`
with one line naming the file and the problem for anything malformed, truncated or unknown.

PCD follows the PCL file format v0.7 (http://pointclouds.org/documentation/tutorials/
pcd_file_format.html): ascii, binary (point-major records) and binary_compressed (LZF of the
field-major layout, preceded by the compressed and uncompressed sizes as little-endian uint32).
"""

from __future__ import annotations

import bz2
from dataclasses import dataclass, field
import gzip
import io as io_module
import lzma
import os
from pathlib import Path
import re
import struct
from typing import Any, Dict, List, Optional, Tuple, Union
import warnings

import numpy as np
import plyfile

from . import _lzf
from .models import is_primitive_spec, Model, parse_primitive_spec, PointSet, TriangleMesh
from .types import ConfigError, FileFormatError

PathLike = Union[str, os.PathLike]

__all__ = [
    'Cloud', 'read_cloud', 'read_points', 'read_mesh', 'read_model', 'write_ply', 'write_pcd',
    'write_xyz', 'write_kitti_bin', 'write_obj', 'write_stl', 'write_cloud', 'read_transform',
    'write_transform', 'CLOUD_EXTENSIONS', 'MESH_EXTENSIONS',
]

TEXT_EXTENSIONS = ('.xyz', '.csv', '.txt', '.pts', '.asc', '.xyzn')
CLOUD_EXTENSIONS = ('.ply', '.pcd', '.bin', '.obj', '.stl') + TEXT_EXTENSIONS
MESH_EXTENSIONS = ('.ply', '.obj', '.stl')
_NORMAL_NAMES = (('nx', 'ny', 'nz'), ('normal_x', 'normal_y', 'normal_z'))


@dataclass
class Cloud:
    """
    A point cloud read from a file.

    ``points`` (N, 3) float64 (z = 0 when the file is 2D, then ``dim`` is 2); ``normals``
    (N, 3) or None; ``fields`` holds every other per-point field by name (intensity, time,
    rgb, ...), (N,) or (N, k). ``index`` gives each point's row in the file (rows with NaN/inf
    coordinates are dropped; ``dropped`` counts them). ``organized_shape`` is (height, width)
    for an organized PCD, whose row-major grid position is ``index``.
    """

    points: np.ndarray
    normals: Optional[np.ndarray] = None
    fields: Dict[str, np.ndarray] = field(default_factory=dict)
    dim: int = 3
    index: Optional[np.ndarray] = None
    dropped: int = 0
    organized_shape: Optional[Tuple[int, int]] = None
    faces: Optional[np.ndarray] = None
    path: str = ''

    def __len__(self) -> int:
        return int(self.points.shape[0])


# ------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------

#: text files may come compressed; the opener by the last suffix
_TEXT_OPENERS = {'.bz2': bz2.open, '.gz': gzip.open, '.xz': lzma.open}
COMPRESSED_SUFFIXES = tuple(_TEXT_OPENERS)


def open_text(path: PathLike):
    """Open a text file for reading, decompressing ``.bz2``, ``.gz`` or ``.xz`` by suffix."""
    p = Path(path)
    return _TEXT_OPENERS.get(p.suffix.lower(), open)(p, 'rt', errors='replace')


def _check_file(path: PathLike) -> Path:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f'{path}: no such file')
    if p.is_dir():
        raise IsADirectoryError(f'{path}: is a directory, expected a file')
    return p


def _finish(path: PathLike, points: np.ndarray, normals: Optional[np.ndarray],
            fields: Dict[str, np.ndarray], dim: int = 3, keep_invalid: bool = False,
            organized_shape=None, faces=None) -> Cloud:
    """Convert to float64 (N, 3), drop non-finite points (and their fields)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2:
        pts = pts.reshape(-1, 3)
    if pts.shape[1] == 2:
        pts = np.column_stack([pts, np.zeros(pts.shape[0])])
    n = pts.shape[0]
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
    index = np.arange(n)
    dropped = 0
    if not keep_invalid and faces is None:
        ok = np.all(np.isfinite(pts), axis=1)
        dropped = int(n - ok.sum())
        if dropped:
            warnings.warn(f'{path}: dropped {dropped} of {n} points with NaN/inf coordinates',
                          stacklevel=3)
            pts, index = pts[ok], index[ok]
            normals = None if normals is None else normals[ok]
            fields = {k: v[ok] for k, v in fields.items()}
    elif faces is not None and not np.all(np.isfinite(pts)):
        raise FileFormatError(f'{path}: mesh has vertices with NaN/inf coordinates')
    return Cloud(points=pts, normals=normals, fields=fields, dim=dim, index=index,
                 dropped=dropped, organized_shape=organized_shape, faces=faces, path=str(path))


def _format_of(path: PathLike) -> str:
    ext = Path(path).suffix.lower()
    if ext in TEXT_EXTENSIONS:
        return 'text'
    if ext in CLOUD_EXTENSIONS:
        return ext[1:]
    known = ', '.join(CLOUD_EXTENSIONS)
    raise FileFormatError(f'{path}: unknown file type {ext or "(no extension)"!r}; '
                          f'known: {known}')


def _split_normals(path, names: List[str], columns: Dict[str, np.ndarray]
                   ) -> Tuple[np.ndarray, Optional[np.ndarray], Dict[str, np.ndarray], int]:
    """Pick x, y, (z) and normals out of named columns; the rest become fields."""
    lower = {n.lower(): n for n in names}
    if 'x' not in lower or 'y' not in lower:
        raise FileFormatError(f'{path}: no x/y coordinate fields (has {", ".join(names)})')
    dim = 3 if 'z' in lower else 2
    used = [lower['x'], lower['y']] + ([lower['z']] if dim == 3 else [])
    pts = np.column_stack([np.asarray(columns[n], dtype=np.float64).reshape(-1) for n in used])
    normals = None
    for triple in _NORMAL_NAMES:
        if all(t in lower for t in triple):
            cols = [lower[t] for t in triple]
            normals = np.column_stack([np.asarray(columns[c], dtype=np.float64).reshape(-1)
                                       for c in cols])
            used += cols
            break
    fields = {n: columns[n] for n in names if n not in used}
    return pts, normals, fields, dim


def _fan(path, polys: List[np.ndarray]) -> np.ndarray:
    """Fan-triangulate polygons given as index arrays; (F, 3) intp."""
    lengths = np.fromiter((len(p) for p in polys), dtype=np.intp, count=len(polys))
    if lengths.size and lengths.min() < 3:
        bad = int(np.argmax(lengths < 3))
        raise FileFormatError(f'{path}: face {bad} has {lengths[bad]} vertices, need >= 3')
    if lengths.size and np.all(lengths == 3):
        return np.asarray(np.vstack(polys), dtype=np.intp).reshape(-1, 3)
    tris = []
    for p in polys:
        p = np.asarray(p, dtype=np.intp)
        if p.size == 3:
            tris.append(p[None])
        else:
            tris.append(np.column_stack([np.full(p.size - 2, p[0]), p[1:-1], p[2:]]))
    return np.vstack(tris) if tris else np.zeros((0, 3), dtype=np.intp)


def _check_faces(path, faces: np.ndarray, nv: int) -> np.ndarray:
    faces = np.asarray(faces, dtype=np.intp).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= nv):
        raise FileFormatError(f'{path}: face indices out of range [0, {nv - 1}] '
                              f'(found {faces.min()}..{faces.max()})')
    return faces


# ------------------------------------------------------------------------------------------
# PLY
# ------------------------------------------------------------------------------------------

_PLY_SCALARS = {'char': 'i1', 'int8': 'i1', 'uchar': 'u1', 'uint8': 'u1', 'short': 'i2',
                'int16': 'i2', 'ushort': 'u2', 'uint16': 'u2', 'int': 'i4', 'int32': 'i4',
                'uint': 'u4', 'uint32': 'u4', 'float': 'f4', 'float32': 'f4', 'double': 'f8',
                'float64': 'f8'}


def _read_ply_ascii_fast(path: Path, raw: bytes, keep_invalid: bool) -> Optional[Cloud]:
    """
    Vectorised reader for the common ASCII PLY layout, or None to let plyfile read it.

    Applies when the vertex element comes first with scalar properties only and is followed
    by at most a face element with one ``vertex_indices`` list; later elements (such as the
    Stanford scans' ``range_grid``) are not needed and are skipped. plyfile parses every
    element of an ASCII file line by line in Python; here the vertex block is split and
    converted by numpy in one pass.
    """
    end = raw.find(b'end_header')
    if not raw.startswith(b'ply') or end < 0:
        return None
    head = raw[:end].decode('ascii', errors='replace').splitlines()
    if len(head) < 2 or head[1].split()[:2] != ['format', 'ascii']:
        return None
    elements: List[Tuple[str, int, List[List[str]]]] = []
    for line in head[2:]:
        t = line.split()
        if not t or t[0] in ('comment', 'obj_info'):
            continue
        if t[0] == 'element' and len(t) == 3:
            try:
                elements.append((t[1], int(t[2]), []))
            except ValueError:
                return None
        elif t[0] == 'property' and elements:
            elements[-1][2].append(t[1:])
        else:
            return None
    if not elements or elements[0][0] != 'vertex':
        return None
    _, nv, vprops = elements[0]
    if any(len(pr) != 2 or pr[0] not in _PLY_SCALARS for pr in vprops):
        return None
    nf = 0
    if len(elements) > 1 and elements[1][0] == 'face':
        fprops = elements[1][2]
        if len(fprops) != 1 or fprops[0][0] != 'list' or \
                fprops[0][3] not in ('vertex_indices', 'vertex_index'):
            return None
        nf = elements[1][1]
    body = raw[raw.find(b'\n', end) + 1:]
    lines = body.split(b'\n', nv + nf)
    vlines = lines[:nv]
    names = [pr[1] for pr in vprops]
    tokens = b' '.join(vlines).split()
    if len(vlines) < nv or len(tokens) != nv * len(names):
        have = len([ln for ln in vlines if ln.strip()])
        raise FileFormatError(f'{path}: header says {nv} vertices with {len(names)} '
                              f'properties but the data holds {have} vertex lines '
                              f'({len(tokens)} values)')
    try:
        table = np.array(tokens, dtype=np.float64).reshape(nv, len(names))
    except ValueError:
        raise FileFormatError(f'{path}: non-numeric vertex data') from None
    columns = {n: table[:, k].astype(_PLY_SCALARS[pr[0]]) if _PLY_SCALARS[pr[0]][0] != 'f'
               else table[:, k] for k, (pr, n) in enumerate(zip(vprops, names))}
    pts, normals, fields, dim = _split_normals(path, names, columns)
    faces = None
    if nf:
        flines = lines[nv:nv + nf]
        if len(flines) < nf or (nf and not flines[-1].strip()):
            raise FileFormatError(f'{path}: header says {nf} faces but the data ends after '
                                  f'{len([ln for ln in flines if ln.strip()])}')
        ftok = b' '.join(flines).split()
        try:
            fvals = np.array(ftok, dtype=np.int64)
        except ValueError:
            raise FileFormatError(f'{path}: non-integer face data') from None
        if fvals.size == 4 * nf and np.all(fvals[::4] == 3):
            faces = fvals.reshape(nf, 4)[:, 1:]
        else:
            polys, pos = [], 0
            for _ in range(nf):
                if pos >= fvals.size:
                    raise FileFormatError(f'{path}: face data ends early')
                k = int(fvals[pos])
                polys.append(fvals[pos + 1:pos + 1 + k])
                if polys[-1].size != k:
                    raise FileFormatError(f'{path}: face data ends early')
                pos += k + 1
            faces = _fan(path, polys)
        faces = _check_faces(path, faces, nv)
    return _finish(path, pts, normals, fields, dim, keep_invalid, faces=faces)


def _read_ply(path: Path, keep_invalid: bool) -> Cloud:
    with open(path, 'rb') as fh:
        raw = fh.read()
    if not raw:
        raise FileFormatError(f'{path}: empty file')
    if not raw.startswith(b'ply'):
        raise FileFormatError(f'{path}: not a PLY file (does not start with "ply")')
    fast = _read_ply_ascii_fast(path, raw, keep_invalid)
    if fast is not None:
        return fast
    try:
        with warnings.catch_warnings():
            # the Stanford scans' empty range_grid rows make numpy warn on each empty list
            warnings.filterwarnings('ignore', message='.*input contained no data.*')
            ply = plyfile.PlyData.read(io_module.BytesIO(raw))
    except (plyfile.PlyParseError, ValueError, TypeError, IndexError, KeyError,
            struct.error, EOFError, UnicodeDecodeError) as err:
        msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise FileFormatError(f'{path}: malformed PLY file ({msg})') from None
    names = [e.name for e in ply.elements]
    if 'vertex' not in names:
        raise FileFormatError(f'{path}: PLY file has no vertex element (has {names})')
    vert = ply['vertex'].data
    props = list(vert.dtype.names or ())
    columns = {}
    for n in props:
        col = vert[n]
        if col.dtype == object:
            continue          # list properties of vertices are not per-point scalars
        columns[n] = np.asarray(col)
    pts, normals, fields, dim = _split_normals(path, [n for n in props if n in columns],
                                               columns)
    faces = None
    if 'face' in names and ply['face'].count > 0:
        fdata = ply['face'].data
        key = next((k for k in ('vertex_indices', 'vertex_index') if k in fdata.dtype.names),
                   None)
        if key is None:
            raise FileFormatError(f'{path}: face element has no vertex_indices property')
        faces = _check_faces(path, _fan(path, list(fdata[key])), pts.shape[0])
    return _finish(path, pts, normals, fields, dim, keep_invalid, faces=faces)


def write_ply(path: PathLike, points, fields: Optional[Dict[str, np.ndarray]] = None,
              faces=None, binary: bool = True, normals=None, dtype='float32',
              byte_order: str = '<') -> None:
    """
    Write points (N, 3) (with optional normals, per-point ``fields`` and triangle ``faces``).

    ``binary`` selects binary (``byte_order`` '<' little or '>' big endian) or ASCII;
    ``dtype`` is the coordinate type ('float32' or 'float64').
    """
    pts = _points_for_write(points)
    fdt = np.dtype(dtype)
    cols = [('x', fdt, pts[:, 0]), ('y', fdt, pts[:, 1]), ('z', fdt, pts[:, 2])]
    if normals is not None:
        nrm = _per_point(normals, pts.shape[0], 'normals', width=3)
        cols += [(n, fdt, nrm[:, k]) for k, n in enumerate(('nx', 'ny', 'nz'))]
    for name, value in (fields or {}).items():
        v = _per_point(value, pts.shape[0], name)
        if v.ndim == 2:
            cols += [(f'{name}_{k}', v.dtype, v[:, k]) for k in range(v.shape[1])]
        else:
            cols.append((name, v.dtype, v))
    arr = np.empty(pts.shape[0], dtype=[(n, d) for n, d, _ in cols])
    for n, _, v in cols:
        arr[n] = v
    elements = [plyfile.PlyElement.describe(arr, 'vertex')]
    if faces is not None:
        f = np.asarray(faces, dtype=np.int32)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f'Expected `faces` to have shape (F, 3), got {f.shape}')
        farr = np.empty(f.shape[0], dtype=[('vertex_indices', 'i4', (3,))])
        farr['vertex_indices'] = f
        elements.append(plyfile.PlyElement.describe(
            farr, 'face', len_types={'vertex_indices': 'u1'}, val_types={'vertex_indices': 'i4'}))
    ply = plyfile.PlyData(elements, text=not binary, byte_order=byte_order if binary else '=')
    ply.write(str(path))


# ------------------------------------------------------------------------------------------
# PCD
# ------------------------------------------------------------------------------------------

_PCD_TYPES = {('F', 4): 'f4', ('F', 8): 'f8', ('I', 1): 'i1', ('I', 2): 'i2', ('I', 4): 'i4',
              ('I', 8): 'i8', ('U', 1): 'u1', ('U', 2): 'u2', ('U', 4): 'u4', ('U', 8): 'u8'}


def _parse_pcd_header(path, raw: bytes) -> Tuple[Dict[str, List[str]], int]:
    header: Dict[str, List[str]] = {}
    pos = 0
    while True:
        end = raw.find(b'\n', pos)
        if end < 0:
            if 'DATA' not in header:
                raise FileFormatError(f'{path}: PCD header has no DATA line')
            end = len(raw)
        try:
            line = raw[pos:end].decode('ascii').strip()
        except UnicodeDecodeError:
            raise FileFormatError(f'{path}: not a PCD file (binary bytes in the header)') \
                from None
        pos = end + 1
        if not line or line.startswith('#'):
            if pos >= len(raw):
                raise FileFormatError(f'{path}: PCD header has no DATA line')
            continue
        key, *values = line.split()
        key = key.upper()
        if key == 'COLUMNS':
            key = 'FIELDS'
        if key not in ('VERSION', 'FIELDS', 'SIZE', 'TYPE', 'COUNT', 'WIDTH', 'HEIGHT',
                       'VIEWPOINT', 'POINTS', 'DATA'):
            if not header:
                raise FileFormatError(f'{path}: not a PCD file (starts with {line[:40]!r})')
            raise FileFormatError(f'{path}: unknown PCD header line {line[:60]!r}')
        header[key] = values
        if key == 'DATA':
            return header, min(pos, len(raw))


def _pcd_int(path, header, key, default=None) -> int:
    if key not in header:
        if default is None:
            raise FileFormatError(f'{path}: PCD header has no {key} line')
        return default
    vals = header[key]
    try:
        (v,) = vals
        v = int(v)
        if v < 0:
            raise ValueError
        return v
    except ValueError:
        raise FileFormatError(f'{path}: bad PCD {key} {" ".join(vals)!r}') from None


def _read_pcd(path: Path, keep_invalid: bool) -> Cloud:
    raw = path.read_bytes()
    if not raw:
        raise FileFormatError(f'{path}: empty file')
    header, offset = _parse_pcd_header(path, raw)
    names = header.get('FIELDS')
    if not names:
        raise FileFormatError(f'{path}: PCD header has no FIELDS')
    nf = len(names)
    try:
        sizes = [int(s) for s in header.get('SIZE', [])]
        counts = [int(c) for c in header.get('COUNT', ['1'] * nf)]
    except ValueError:
        raise FileFormatError(f'{path}: bad PCD SIZE/COUNT values') from None
    types = [t.upper() for t in header.get('TYPE', [])]
    if not (len(sizes) == len(types) == len(counts) == nf):
        raise FileFormatError(f'{path}: PCD header has {nf} FIELDS but {len(sizes)} SIZE, '
                              f'{len(types)} TYPE and {len(counts)} COUNT entries')
    dts = []
    for n, t, s in zip(names, types, sizes):
        if (t, s) not in _PCD_TYPES:
            raise FileFormatError(f'{path}: field {n!r} has unsupported TYPE {t} SIZE {s}')
        dts.append(np.dtype('<' + _PCD_TYPES[(t, s)]))
    if any(c < 1 for c in counts):
        raise FileFormatError(f'{path}: PCD COUNT values must be >= 1')
    width = _pcd_int(path, header, 'WIDTH')
    height = _pcd_int(path, header, 'HEIGHT', default=1)
    npts = _pcd_int(path, header, 'POINTS', default=width * height)
    if npts != width * height:
        raise FileFormatError(f'{path}: header says POINTS {npts} but WIDTH x HEIGHT = '
                              f'{width} x {height}')
    mode = (header['DATA'] or [''])[0].lower()
    body = raw[offset:]
    per_point = sum(counts)
    struct_dt = np.dtype([(f'f{k}', dt, (c,)) for k, (dt, c) in enumerate(zip(dts, counts))])
    if mode == 'ascii':
        text = body.decode('ascii', errors='replace')
        lines = [ln for ln in text.splitlines() if ln.strip()]
        if len(lines) < npts:
            raise FileFormatError(f'{path}: header says {npts} points but data holds '
                                  f'{len(lines)}')
        lines = lines[:npts]
        tokens = ' '.join(lines).split()
        if len(tokens) != npts * per_point:
            bad = next((i for i, ln in enumerate(lines) if len(ln.split()) != per_point), 0)
            raise FileFormatError(f'{path}: data line {bad + 1} has '
                                  f'{len(lines[bad].split())} values, expected {per_point}')
        try:
            table = np.array(tokens, dtype=np.float64).reshape(npts, per_point)
        except ValueError:
            raise FileFormatError(f'{path}: PCD ascii data holds a non-numeric value') from None
        columns, c0 = [], 0
        for dt, c in zip(dts, counts):
            col = table[:, c0:c0 + c]
            columns.append(col.astype(dt) if dt.kind != 'f' else col)
            c0 += c
    elif mode == 'binary':
        have = len(body) // struct_dt.itemsize if struct_dt.itemsize else 0
        if have < npts:
            raise FileFormatError(f'{path}: header says {npts} points but data holds {have}')
        rec = np.frombuffer(body, dtype=struct_dt, count=npts)
        columns = [rec[f'f{k}'] for k in range(nf)]
    elif mode == 'binary_compressed':
        if len(body) < 8:
            raise FileFormatError(f'{path}: binary_compressed data is missing its size header')
        csize, usize = struct.unpack('<II', body[:8])
        if len(body) - 8 < csize:
            raise FileFormatError(f'{path}: compressed data holds {len(body) - 8} bytes but '
                                  f'its header says {csize}')
        need = npts * struct_dt.itemsize
        if usize != need:
            raise FileFormatError(f'{path}: header says {npts} points ({need} bytes) but the '
                                  f'compressed data expands to {usize} bytes')
        try:
            data = _lzf.decompress(body[8:8 + csize], usize) if usize else b''
        except _lzf.LZFError as err:
            raise FileFormatError(f'{path}: corrupt binary_compressed data ({err})') from None
        columns, pos = [], 0
        for dt, c in zip(dts, counts):
            nbytes = npts * c * dt.itemsize
            columns.append(np.frombuffer(data, dtype=dt, count=npts * c, offset=pos)
                           .reshape(npts, c))
            pos += nbytes
    else:
        raise FileFormatError(f'{path}: unknown PCD DATA type {mode!r} '
                              '(expected ascii, binary or binary_compressed)')
    named: Dict[str, np.ndarray] = {}
    order: List[str] = []
    for n, col, c in zip(names, columns, counts):
        if n == '_':
            continue
        col = np.asarray(col).reshape(npts, c)
        named[n] = col[:, 0].copy() if c == 1 else col.copy()
        order.append(n)
    pts, normals, fields, dim = _split_normals(path, order, named)
    shape = (height, width) if height > 1 else None
    return _finish(path, pts, normals, fields, dim, keep_invalid, organized_shape=shape)


def write_pcd(path: PathLike, points, fields: Optional[Dict[str, np.ndarray]] = None,
              binary: bool = True, normals=None, compressed: bool = False, dtype='float32',
              organized_shape: Optional[Tuple[int, int]] = None) -> None:
    """Write a PCD v0.7 file: ``binary`` (default), ascii, or ``compressed`` (LZF)."""
    pts = _points_for_write(points, allow_nan=True)
    n = pts.shape[0]
    fdt = np.dtype(dtype)
    cols: List[Tuple[str, np.ndarray]] = [(a, pts[:, k].astype(fdt)) for k, a in
                                          enumerate('xyz')]
    if normals is not None:
        nrm = _per_point(normals, n, 'normals', width=3)
        cols += [(f'normal_{a}', nrm[:, k].astype(fdt)) for k, a in enumerate('xyz')]
    for name, value in (fields or {}).items():
        if not re.fullmatch(r'[A-Za-z_][A-Za-z0-9_]*', name):
            raise ValueError(f'PCD field name {name!r} must be an identifier')
        cols.append((name, _per_point(value, n, name)))
    specs = []
    for name, v in cols:
        kind = {'f': 'F', 'i': 'I', 'u': 'U', 'b': 'U'}.get(v.dtype.kind)
        if kind is None:
            raise ValueError(f'field {name!r} has unsupported dtype {v.dtype}')
        if v.dtype.kind == 'b':
            v = v.astype(np.uint8)
        specs.append((name, kind, v.dtype.itemsize, 1 if v.ndim == 1 else v.shape[1], v))
    h, w = organized_shape if organized_shape else (1, n)
    if h * w != n:
        raise ValueError(f'organized_shape {organized_shape} does not hold {n} points')
    mode = 'binary_compressed' if compressed else ('binary' if binary else 'ascii')
    head = ('# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n'
            f'FIELDS {" ".join(s[0] for s in specs)}\n'
            f'SIZE {" ".join(str(s[2]) for s in specs)}\n'
            f'TYPE {" ".join(s[1] for s in specs)}\n'
            f'COUNT {" ".join(str(s[3]) for s in specs)}\n'
            f'WIDTH {w}\nHEIGHT {h}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {mode}\n')
    with open(path, 'wb') as fh:
        fh.write(head.encode('ascii'))
        if mode == 'ascii':
            parts = []
            for _, kind, size, count, v in specs:
                v2 = v.reshape(n, -1)
                if kind == 'F':
                    fmt = '%.9g' if size == 4 else '%.17g'
                    parts.append(np.char.mod(fmt, v2))
                else:
                    parts.append(np.char.mod('%d', v2))
            table = np.hstack(parts) if parts else np.zeros((n, 0), dtype=str)
            fh.write(('\n'.join(' '.join(row) for row in table) + '\n').encode('ascii'))
        elif mode == 'binary':
            dt = np.dtype([(f'f{k}', s[4].dtype.newbyteorder('<'), (s[3],))
                           for k, s in enumerate(specs)])
            rec = np.empty(n, dtype=dt)
            for k, s in enumerate(specs):
                rec[f'f{k}'] = s[4].reshape(n, s[3])
            fh.write(rec.tobytes())
        else:
            data = b''.join(s[4].astype(s[4].dtype.newbyteorder('<')).tobytes()
                            for s in specs)
            comp = _lzf.compress(data)
            fh.write(struct.pack('<II', len(comp), len(data)) + comp)


# ------------------------------------------------------------------------------------------
# Text (XYZ / CSV / TXT)
# ------------------------------------------------------------------------------------------

_NUMBER = re.compile(r'^[+-]?(\d+\.?\d*([eE][+-]?\d+)?|\.\d+([eE][+-]?\d+)?|nan|inf|infinity)$',
                     re.IGNORECASE)


def _read_text(path: Path, keep_invalid: bool) -> Cloud:
    raw = path.read_bytes()
    if not raw.strip():
        raise FileFormatError(f'{path}: empty file')
    if b'\x00' in raw[:4096]:
        raise FileFormatError(f'{path}: not a text point file (binary data)')
    try:
        text = raw.decode('utf-8-sig')
    except UnicodeDecodeError:
        raise FileFormatError(f'{path}: not a text point file (not UTF-8)') from None
    lines = []
    for lineno, ln in enumerate(text.splitlines(), start=1):
        s = ln.strip()
        if s and not s.startswith(('#', '//', '%')):
            lines.append((lineno, s))
    if not lines:
        raise FileFormatError(f'{path}: no data lines')
    comma = ',' in lines[0][1] or (len(lines) > 1 and ',' in lines[1][1])
    delim = ',' if comma else None

    def tokens(s: str) -> List[str]:
        return [t.strip() for t in s.split(delim)] if delim else s.split()

    first = tokens(lines[0][1])
    names = None
    if not all(_NUMBER.match(t) for t in first if t):
        names = [t.strip().strip('"\'') for t in first]
        lines = lines[1:]
        if not lines:
            raise FileFormatError(f'{path}: header line but no data')
    ncol = len(tokens(lines[0][1]))
    if names is not None and len(names) != ncol:
        raise FileFormatError(f'{path}: header names {len(names)} columns but line '
                              f'{lines[0][0]} has {ncol} values')
    body = '\n'.join(s for _, s in lines)
    flat = body.replace(',', ' ').split() if delim else body.split()
    if len(flat) != ncol * len(lines):
        for lineno, s in lines:
            k = len(tokens(s))
            if k != ncol:
                raise FileFormatError(f'{path}: line {lineno} has {k} values, expected {ncol}')
    try:
        table = np.array(flat, dtype=np.float64).reshape(len(lines), ncol)
    except ValueError:
        for lineno, s in lines:
            for t in tokens(s):
                if not _NUMBER.match(t):
                    raise FileFormatError(f'{path}: line {lineno}: {t!r} is not a number') \
                        from None
        raise FileFormatError(f'{path}: non-numeric data') from None
    if names is None:
        if ncol < 2:
            raise FileFormatError(f'{path}: {ncol} column(s); expected x y [z ...]')
        if ncol == 2:
            names = ['x', 'y']
        elif ncol == 4:
            names = ['x', 'y', 'z', 'intensity']
        elif ncol == 6:
            names = ['x', 'y', 'z', 'nx', 'ny', 'nz']
        else:
            names = ['x', 'y', 'z'] + [f'col{k}' for k in range(3, ncol)]
    if len(set(names)) != len(names):
        raise FileFormatError(f'{path}: duplicate column names in header {names}')
    columns = {n: table[:, k] for k, n in enumerate(names)}
    pts, normals, fields, dim = _split_normals(path, names, columns)
    return _finish(path, pts, normals, fields, dim, keep_invalid)


def write_xyz(path: PathLike, points, fields: Optional[Dict[str, np.ndarray]] = None,
              normals=None, delimiter: str = ' ', header: bool = False) -> None:
    """Write a text point file: x y z [nx ny nz] [fields], optionally with a header line."""
    pts = _points_for_write(points, allow_nan=True)
    n = pts.shape[0]
    names, cols = ['x', 'y', 'z'], [pts]
    if normals is not None:
        names += ['nx', 'ny', 'nz']
        cols.append(_per_point(normals, n, 'normals', width=3))
    for name, value in (fields or {}).items():
        v = _per_point(value, n, name).astype(np.float64).reshape(n, -1)
        names += [name] if v.shape[1] == 1 else [f'{name}_{k}' for k in range(v.shape[1])]
        cols.append(v)
    table = np.hstack(cols)
    np.savetxt(path, table, fmt='%.17g', delimiter=delimiter,
               header=delimiter.join(names) if header else '', comments='')


# ------------------------------------------------------------------------------------------
# KITTI .bin
# ------------------------------------------------------------------------------------------

def _read_kitti(path: Path, keep_invalid: bool) -> Cloud:
    size = path.stat().st_size
    if size % 16:
        raise FileFormatError(f'{path}: KITTI .bin size {size} bytes is not a multiple of 16 '
                              '(float32 x y z intensity records)')
    data = np.fromfile(path, dtype='<f4').reshape(-1, 4)
    return _finish(path, data[:, :3], None, {'intensity': data[:, 3].copy()}, 3, keep_invalid)


def write_kitti_bin(path: PathLike, points, intensity=None) -> None:
    """Write float32 x y z intensity records (intensity 0 when not given)."""
    pts = _points_for_write(points, allow_nan=True)
    out = np.zeros((pts.shape[0], 4), dtype='<f4')
    out[:, :3] = pts
    if intensity is not None:
        out[:, 3] = _per_point(intensity, pts.shape[0], 'intensity')
    out.tofile(path)


# ------------------------------------------------------------------------------------------
# OBJ and STL meshes
# ------------------------------------------------------------------------------------------

def _read_obj(path: Path, keep_invalid: bool) -> Cloud:
    try:
        text = path.read_text(encoding='utf-8', errors='strict')
    except UnicodeDecodeError:
        raise FileFormatError(f'{path}: not an OBJ text file (not UTF-8)') from None
    verts: List[List[float]] = []
    normals: List[List[float]] = []
    polys: List[np.ndarray] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split('#', 1)[0].split()
        if not parts:
            continue
        tag = parts[0]
        try:
            if tag == 'v':
                if len(parts) < 4:
                    raise ValueError('vertex needs x y z')
                verts.append([float(t) for t in parts[1:4]])
            elif tag == 'vn':
                normals.append([float(t) for t in parts[1:4]])
            elif tag == 'f':
                if len(parts) < 4:
                    raise ValueError(f'face has {len(parts) - 1} vertices, need >= 3')
                idx = []
                nv = len(verts)
                for t in parts[1:]:
                    i = int(t.split('/')[0])
                    if i == 0:
                        raise ValueError('index 0 (OBJ indices start at 1)')
                    j = nv + i if i < 0 else i - 1
                    if not 0 <= j < nv:
                        raise ValueError(f'vertex index {i} out of range (only {nv} vertices '
                                         'so far)')
                    idx.append(j)
                polys.append(np.asarray(idx, dtype=np.intp))
        except ValueError as err:
            raise FileFormatError(f'{path}: line {lineno}: bad {tag!r} record ({err})') \
                from None
    if not verts:
        raise FileFormatError(f'{path}: OBJ file has no vertices')
    pts = np.asarray(verts, dtype=np.float64)
    nrm = None
    if len(normals) == len(verts):
        nrm = np.asarray(normals, dtype=np.float64)
    faces = _fan(path, polys) if polys else None
    return _finish(path, pts, nrm, {}, 3, keep_invalid, faces=faces)


def _read_stl(path: Path, keep_invalid: bool) -> Cloud:
    raw = path.read_bytes()
    if not raw:
        raise FileFormatError(f'{path}: empty file')
    binary_ok = len(raw) >= 84 and 84 + 50 * struct.unpack('<I', raw[80:84])[0] == len(raw)
    if binary_ok:
        n = struct.unpack('<I', raw[80:84])[0]
        rec = np.frombuffer(raw, dtype=np.dtype([('n', '<f4', (3,)), ('v', '<f4', (3, 3)),
                                                 ('a', '<u2')]), count=n, offset=84)
        tri = rec['v'].astype(np.float64)
    elif raw.lstrip()[:5].lower() == b'solid':
        text = raw.decode('ascii', errors='replace')
        num = r'[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?nan|[-+]?inf'
        found = re.findall(rf'vertex\s+({num})\s+({num})\s+({num})', text, re.IGNORECASE)
        facets = len(re.findall(r'\bendfacet\b', text, re.IGNORECASE))
        nvert = len(re.findall(r'\bvertex\b', text, re.IGNORECASE))
        if nvert != len(found):
            raise FileFormatError(f'{path}: malformed ASCII STL vertex line')
        if len(found) == 0:
            raise FileFormatError(f'{path}: ASCII STL has no facets')
        if len(found) != 3 * facets or not re.search(r'\bendsolid\b', text, re.IGNORECASE):
            raise FileFormatError(f'{path}: truncated ASCII STL ({len(found)} vertices in '
                                  f'{facets} complete facets, no endsolid)'
                                  if not re.search(r'\bendsolid\b', text, re.IGNORECASE) else
                                  f'{path}: ASCII STL has {len(found)} vertices for '
                                  f'{facets} facets (need 3 each)')
        tri = np.asarray(found, dtype=np.float64).reshape(-1, 3, 3)
    else:
        if len(raw) >= 84:
            n = struct.unpack('<I', raw[80:84])[0]
            raise FileFormatError(f'{path}: binary STL header says {n} triangles '
                                  f'({84 + 50 * n} bytes) but the file has {len(raw)} bytes')
        raise FileFormatError(f'{path}: not an STL file ({len(raw)} bytes)')
    flat = tri.reshape(-1, 3)
    if not np.all(np.isfinite(flat)):
        raise FileFormatError(f'{path}: STL has vertices with NaN/inf coordinates')
    verts, inverse = np.unique(flat, axis=0, return_inverse=True)
    faces = inverse.reshape(-1, 3).astype(np.intp)
    return _finish(path, verts, None, {}, 3, keep_invalid, faces=faces)


def write_obj(path: PathLike, vertices, faces) -> None:
    """Write an OBJ mesh (``v`` and 1-based ``f`` records)."""
    v = _points_for_write(vertices)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    with open(path, 'w') as fh:
        fh.write('# written by rangereg_ros\n')
        fh.write(''.join(f'v {a:.17g} {b:.17g} {c:.17g}\n' for a, b, c in v))
        fh.write(''.join(f'f {a + 1} {b + 1} {c + 1}\n' for a, b, c in f))


def write_stl(path: PathLike, vertices, faces, binary: bool = True) -> None:
    """Write an STL mesh (binary float32 by default, or ASCII)."""
    v = _points_for_write(vertices)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    tri = v[f]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.where(ln > 0, nrm / np.where(ln > 0, ln, 1), 0.0)
    if binary:
        rec = np.zeros(f.shape[0], dtype=np.dtype([('n', '<f4', (3,)), ('v', '<f4', (3, 3)),
                                                   ('a', '<u2')]))
        rec['n'], rec['v'] = nrm, tri
        with open(path, 'wb') as fh:
            fh.write(b'binary STL written by rangereg_ros'.ljust(80, b' '))
            fh.write(struct.pack('<I', f.shape[0]))
            fh.write(rec.tobytes())
        return
    out = ['solid rangereg_ros']
    for n, t in zip(nrm, tri):
        out.append(f'  facet normal {n[0]:.9g} {n[1]:.9g} {n[2]:.9g}\n    outer loop')
        out += [f'      vertex {p[0]:.17g} {p[1]:.17g} {p[2]:.17g}' for p in t]
        out.append('    endloop\n  endfacet')
    out.append('endsolid rangereg_ros\n')
    Path(path).write_text('\n'.join(out))


# ------------------------------------------------------------------------------------------
# Public readers
# ------------------------------------------------------------------------------------------

_READERS = {'ply': _read_ply, 'pcd': _read_pcd, 'text': _read_text, 'bin': _read_kitti,
            'obj': _read_obj, 'stl': _read_stl}


def read_cloud(path: PathLike, keep_invalid: bool = False) -> Cloud:
    """
    Read a point cloud (PLY, PCD, XYZ/CSV/TXT, KITTI .bin, or mesh vertices of OBJ/STL).

    Points with NaN/inf coordinates are dropped unless ``keep_invalid`` (then an organized
    PCD keeps its full grid).
    """
    fmt = _format_of(path)
    p = _check_file(path)
    try:
        return _READERS[fmt](p, keep_invalid)
    except FileFormatError:
        raise
    except (MemoryError, OSError):
        raise
    except Exception as err:    # any other parser failure is a malformed file
        raise FileFormatError(f'{path}: cannot read {fmt} file ({type(err).__name__}: '
                              f'{err})') from None


def read_points(path: PathLike) -> np.ndarray:
    """Read the finite points of a cloud file as (N, 3) float64."""
    return read_cloud(path).points


def read_mesh(path: PathLike) -> TriangleMesh:
    """Read a triangle mesh from PLY (with a face element), OBJ or STL."""
    ext = Path(path).suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise FileFormatError(f'{path}: not a mesh file type {ext or "(none)"!r}; '
                              f'known: {", ".join(MESH_EXTENSIONS)}')
    cloud = read_cloud(path)
    if cloud.faces is None or cloud.faces.shape[0] == 0:
        raise FileFormatError(f'{path}: has no faces (a point cloud, not a mesh)')
    try:
        return TriangleMesh(cloud.points, cloud.faces)
    except ValueError as err:
        raise FileFormatError(f'{path}: invalid mesh ({err})') from None


def read_model(source: Union[PathLike, Model]) -> Model:
    """
    Load a registration target from a file or a primitive spec string.

    Files with faces give a :class:`TriangleMesh`, other files a :class:`PointSet` (with the
    file's normals when it has them); ``'sphere:radius=0.5,center=0;0;0'`` and the other
    specs of :func:`~rangereg_ros.core.models.parse_primitive_spec` give analytic models.
    """
    if isinstance(source, Model):
        return source
    text = os.fspath(source)
    if not Path(text).exists() and is_primitive_spec(text):
        return parse_primitive_spec(text)
    cloud = read_cloud(text)
    if cloud.faces is not None and cloud.faces.shape[0] > 0:
        try:
            return TriangleMesh(cloud.points, cloud.faces)
        except ValueError as err:
            raise FileFormatError(f'{text}: invalid mesh ({err})') from None
    if len(cloud) == 0:
        raise FileFormatError(f'{text}: holds no valid points')
    pts = cloud.points[:, :2] if cloud.dim == 2 else cloud.points
    nrm = None if cloud.normals is None else cloud.normals[:, :cloud.dim]
    return PointSet(pts, nrm)


def write_cloud(path: PathLike, points, fields=None, normals=None, **kwargs) -> None:
    """Write points to a file whose extension picks the format (.ply .pcd .xyz/.csv/.txt .bin)."""
    fmt = _format_of(path)
    if fmt == 'ply':
        write_ply(path, points, fields=fields, normals=normals, **kwargs)
    elif fmt == 'pcd':
        write_pcd(path, points, fields=fields, normals=normals, **kwargs)
    elif fmt == 'text':
        delim = ',' if Path(path).suffix.lower() == '.csv' else ' '
        write_xyz(path, points, fields=fields, normals=normals,
                  delimiter=kwargs.pop('delimiter', delim), **kwargs)
    elif fmt == 'bin':
        write_kitti_bin(path, points, None if not fields else fields.get('intensity'))
    else:
        raise FileFormatError(f'{path}: write_cloud cannot write {fmt} files; use write_obj / '
                              'write_stl for meshes')


# ------------------------------------------------------------------------------------------
# Transforms
# ------------------------------------------------------------------------------------------

def read_transform(path: PathLike, check_rigid: bool = True, tol: float = 1e-4) -> np.ndarray:
    """
    Read a 4x4 (or 3x4) matrix written as rows of numbers; returns (4, 4) float64.

    Separators may be spaces, tabs or commas, '#' starts a comment. With ``check_rigid`` the
    rotation block must be orthonormal with determinant +1 (within ``tol``) and the last row
    ``0 0 0 1``.
    """
    p = _check_file(path)
    try:
        text = p.read_text(encoding='utf-8')
    except UnicodeDecodeError:
        raise FileFormatError(f'{path}: not a text matrix file') from None
    values = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        body = line.split('#', 1)[0].replace(',', ' ').replace(';', ' ')
        body = body.replace('[', ' ').replace(']', ' ')
        for tok in body.split():
            try:
                values.append(float(tok))
            except ValueError:
                raise FileFormatError(f'{path}: line {lineno}: {tok!r} is not a number') \
                    from None
    if len(values) == 16:
        T = np.asarray(values).reshape(4, 4)
    elif len(values) == 12:
        T = np.vstack([np.asarray(values).reshape(3, 4), [0, 0, 0, 1.0]])
    else:
        raise FileFormatError(f'{path}: expected a 4x4 or 3x4 matrix (16 or 12 numbers), '
                              f'found {len(values)} numbers')
    if not np.all(np.isfinite(T)):
        raise FileFormatError(f'{path}: matrix contains NaN or infinite values')
    if check_rigid:
        if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
            raise FileFormatError(f'{path}: last row is {T[3].tolist()}, expected [0, 0, 0, 1]')
        R = T[:3, :3]
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        if err > tol or np.linalg.det(R) < 0:
            raise FileFormatError(f'{path}: not a rigid transform (rotation block off '
                                  f'orthonormal by {err:.2g}, det {np.linalg.det(R):.4g})')
    return T


def write_transform(path: PathLike, T) -> None:
    """Write a 4x4 matrix as four rows of full-precision numbers."""
    M = np.asarray(T, dtype=np.float64)
    if M.shape == (3, 4):
        M = np.vstack([M, [0, 0, 0, 1.0]])
    if M.shape != (4, 4):
        raise ValueError(f'Expected `T` to have shape (4, 4) or (3, 4), got {M.shape}')
    Path(path).write_text('\n'.join(' '.join(f'{x:.17g}' for x in row) for row in M) + '\n')


# ------------------------------------------------------------------------------------------
# Write helpers
# ------------------------------------------------------------------------------------------

def _points_for_write(points, allow_nan: bool = False) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f'Expected `points` to have shape (N, 3) or (N, 2), got {p.shape}')
    if p.shape[1] == 2:
        p = np.column_stack([p, np.zeros(p.shape[0])])
    if not allow_nan and not np.all(np.isfinite(p)):
        raise ValueError('`points` contains NaN or infinite coordinates')
    return p


def _per_point(value, n: int, name: str, width: Optional[int] = None) -> np.ndarray:
    v = np.asarray(value)
    if v.shape[0] != n or v.ndim not in (1, 2) or (width is not None and
                                                   (v.ndim != 2 or v.shape[1] != width)):
        want = f'({n},)' if width is None else f'({n}, {width})'
        raise ValueError(f'Expected `{name}` to have shape {want} or ({n}, k), got {v.shape}')
    return v


def load_model(path: str) -> Any:
    """Read a model file with the core reader; clear errors for a missing or bad path."""
    if not path:
        raise ConfigError('reference is model but model_path is empty')
    p = Path(path).expanduser()
    if not p.is_file():
        raise ConfigError(f'model_path {path!r} does not exist or is not a file')
    return read_model(str(p))


def model_points(model: Any) -> np.ndarray:
    """Vertices or points of a model (ndarray, or an object with ``points``/``vertices``)."""
    if model is None:
        return np.zeros((0, 3))
    if isinstance(model, np.ndarray):
        return np.asarray(model, dtype=float)
    for name in ('points', 'vertices'):
        if hasattr(model, name):
            return np.asarray(getattr(model, name), dtype=float)
    raise TypeError(f'cannot take points from a {type(model).__name__}')
