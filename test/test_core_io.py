"""File I/O: real data files, round trips of every format, and every malformed-file error."""

from __future__ import annotations

import struct
import warnings

import numpy as np
import plyfile
import pytest
from scipy.spatial import ConvexHull

from rangereg_ros.core import _lzf, io
from rangereg_ros.core.geometry import make_transform, so3_exp
from rangereg_ros.core.models import ImplicitSurface, PointSet, TriangleMesh
from rangereg_ros.core.types import FileFormatError

from conftest import DATA_DIR
BUNNY = DATA_DIR / 'stanford_bunny_scans'
OUTDOOR = DATA_DIR / 'koide3_gicp_outdoor_pair'
CAR = DATA_DIR / 'libpointmatcher_car_pair'


# -- real files -----------------------------------------------------------------------------

def test_io_reads_bunny_scan_with_range_grid():
    with warnings.catch_warnings():
        warnings.simplefilter('error')            # no range_grid / loadtxt warning leaks out
        cloud = io.read_cloud(BUNNY / 'bun000.ply')
    assert cloud.points.shape == (40256, 3) and cloud.points.dtype == np.float64
    np.testing.assert_allclose(cloud.points.min(0), [-0.0948, 0.0357, -0.0587], atol=1e-4)
    np.testing.assert_allclose(cloud.points.max(0), [0.0610, 0.1879, 0.0587], atol=1e-4)
    assert cloud.faces is None and cloud.dropped == 0
    # the same vertices as plyfile gives (which parses every element, range_grid included)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        ref = plyfile.PlyData.read(str(BUNNY / 'bun090.ply'))['vertex']
    pts = io.read_points(BUNNY / 'bun090.ply')
    np.testing.assert_allclose(pts, np.column_stack([ref['x'], ref['y'], ref['z']]), atol=1e-7)


def test_io_reads_bunny_mesh():
    mesh = io.read_mesh(BUNNY / 'reconstruction' / 'bun_zipper_res2.ply')
    assert isinstance(mesh, TriangleMesh)
    assert mesh.vertices.shape == (8171, 3) and mesh.faces.shape == (16301, 3)
    np.testing.assert_allclose(mesh.vertices.min(0), [-0.0946, 0.0334, -0.0619], atol=1e-4)
    cloud = io.read_cloud(BUNNY / 'reconstruction' / 'bun_zipper_res2.ply')
    assert set(cloud.fields) == {'confidence', 'intensity'}
    assert isinstance(io.read_model(BUNNY / 'reconstruction' / 'bun_zipper_res2.ply'),
                      TriangleMesh)
    assert isinstance(io.read_model(BUNNY / 'bun000.ply'), PointSet)


def test_io_reads_outdoor_pcd_pair_and_transform():
    tgt = io.read_cloud(OUTDOOR / '251370668.pcd')
    src = io.read_cloud(OUTDOOR / '251371071.pcd')
    assert tgt.points.shape == (69088, 3) and src.points.shape == (69792, 3)
    assert tgt.fields['intensity'].shape == (69088,) and tgt.fields['intensity'].max() <= 215
    np.testing.assert_allclose(tgt.points.min(0), [-23.34, -74.68, -2.96], atol=0.01)
    T = io.read_transform(OUTDOOR / 'T_target_source.txt')
    np.testing.assert_allclose(T[:3, 3], [0.4889, 0.1212, -0.0253], atol=1e-4)
    T2 = io.read_transform(OUTDOOR / 'relative.txt')
    np.testing.assert_allclose(T2[:3, 3], [0.4857, 0.1064, -0.0132], atol=1e-4)


def test_io_reads_car_csv_with_and_without_header():
    a = io.read_cloud(CAR / 'car_cloud400.csv')
    b = io.read_cloud(CAR / 'car_cloud401.csv')
    assert a.points.shape == (24989, 3) and a.normals.shape == (24989, 3)
    np.testing.assert_allclose(np.linalg.norm(a.normals, axis=1), 1, atol=1e-4)
    np.testing.assert_allclose(a.points[0], [-3.5376, 0.639553, -1.37678])
    assert b.points.shape == (25193, 3) and b.normals is None
    np.testing.assert_allclose(b.points.min(0), [-58.28, -63.52, -1.54], atol=0.01)
    fish = io.read_cloud(DATA_DIR / 'cpd_nonrigid_probreg' / 'fish_source.txt')
    assert fish.dim == 2 and fish.points.shape == (91, 3) and np.all(fish.points[:, 2] == 0)
    model = io.read_model(DATA_DIR / 'cpd_nonrigid_probreg' / 'fish_source.txt')
    assert model.dim == 2


# -- round trips ----------------------------------------------------------------------------

@pytest.fixture
def cloud(rng):
    pts = rng.normal(size=(257, 3)) * [10, 5, 1]
    nrm = rng.normal(size=(257, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    fields = {'intensity': rng.random(257).astype(np.float32),
              'ring': rng.integers(0, 64, 257).astype(np.uint16),
              'time': rng.random(257)}
    return pts, nrm, fields


@pytest.mark.parametrize('binary,order', [(False, '<'), (True, '<'), (True, '>')])
def test_io_ply_round_trip(tmp_path, cloud, binary, order):
    pts, nrm, fields = cloud
    path = tmp_path / 'c.ply'
    io.write_ply(path, pts, fields=fields, normals=nrm, binary=binary, dtype='float64',
                 byte_order=order)
    if binary:
        assert (b'binary_big_endian' if order == '>' else b'binary_little_endian') in \
            path.read_bytes()[:200]
    back = io.read_cloud(path)
    np.testing.assert_allclose(back.points, pts, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.normals, nrm, atol=1e-12)
    np.testing.assert_allclose(back.fields['intensity'], fields['intensity'], rtol=1e-7)
    np.testing.assert_array_equal(back.fields['ring'], fields['ring'])
    np.testing.assert_allclose(back.fields['time'], fields['time'], rtol=0, atol=1e-12)


@pytest.mark.parametrize('binary', [False, True])
def test_io_ply_mesh_round_trip_with_polygons(tmp_path, binary):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]], float)
    path = tmp_path / 'm.ply'
    faces = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    io.write_ply(path, v, faces=faces, binary=binary)
    mesh = io.read_mesh(path)
    np.testing.assert_array_equal(mesh.faces, faces)
    np.testing.assert_allclose(mesh.vertices, v, atol=1e-7)
    # a quad face is fan-triangulated
    text = ('ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n'
            'property float z\nelement face 1\nproperty list uchar int vertex_indices\n'
            'end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n')
    (tmp_path / 'q.ply').write_text(text)
    np.testing.assert_array_equal(io.read_mesh(tmp_path / 'q.ply').faces, [[0, 1, 2], [0, 2, 3]])


@pytest.mark.parametrize('mode', ['ascii', 'binary', 'binary_compressed'])
def test_io_pcd_round_trip(tmp_path, cloud, mode):
    pts, nrm, fields = cloud
    path = tmp_path / 'c.pcd'
    io.write_pcd(path, pts, fields=fields, normals=nrm, binary=mode != 'ascii',
                 compressed=mode == 'binary_compressed', dtype='float64')
    assert f'DATA {mode}\n'.encode() in path.read_bytes()[:400]
    back = io.read_cloud(path)
    np.testing.assert_allclose(back.points, pts, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.normals, nrm, atol=1e-12)
    np.testing.assert_allclose(back.fields['intensity'], fields['intensity'], rtol=1e-7)
    np.testing.assert_array_equal(back.fields['ring'], fields['ring'])
    # float32 coordinates (the PCL default) round-trip to float32 precision
    io.write_pcd(path, pts, binary=True)
    np.testing.assert_allclose(io.read_points(path), pts.astype(np.float32), rtol=0, atol=0)


def _tiny_lzf(data: bytes) -> bytes:
    """
    Compress with an independent LZF writer for the test.

    Runs of a repeated byte become overlapping back-references (offset 1), everything else
    literals.
    """
    out, i, lit = bytearray(), 0, bytearray()

    def flush():
        for s in range(0, len(lit), 32):
            out.append(len(lit[s:s + 32]) - 1)
            out.extend(lit[s:s + 32])
        lit.clear()
    while i < len(data):
        run = 1
        while i + run < len(data) and data[i + run] == data[i] and run < 265:
            run += 1
        if run >= 4:
            lit.append(data[i])
            flush()
            n = run - 1                      # copy n bytes from 1 behind: an overlapping ref
            if n - 2 < 7:
                out.append(((n - 2) << 5) | 0)
            else:
                out += bytes([(7 << 5) | 0, n - 2 - 7])
            out.append(0)
            i += run
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


def test_io_pcd_binary_compressed_from_independent_compressor(tmp_path):
    # field-major layout: x block, y block, z block, intensity block (runs of equal bytes)
    n = 300
    x = np.zeros(n, '<f4')
    y = np.repeat(np.arange(3, dtype='<f4'), 100)
    z = np.linspace(-1, 1, n).astype('<f4')
    inten = np.full(n, 7.0, '<f4')
    raw = x.tobytes() + y.tobytes() + z.tobytes() + inten.tobytes()
    comp = _tiny_lzf(raw)
    assert len(comp) < len(raw)
    head = ('VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n'
            f'WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary_compressed\n')
    path = tmp_path / 'c.pcd'
    path.write_bytes(head.encode() + struct.pack('<II', len(comp), len(raw)) + comp)
    back = io.read_cloud(path)
    np.testing.assert_array_equal(back.points, np.column_stack([x, y, z]))
    np.testing.assert_array_equal(back.fields['intensity'], inten)
    # and a known byte string: literal 'ab', then copy 4 from 2 behind (overlapping) -> ababab
    assert _lzf.decompress(bytes([1]) + b'ab' + bytes([(2 << 5), 1]), 6) == b'ababab'
    # the library's own compressor round-trips arbitrary data
    blob = np.random.default_rng(1).integers(0, 4, 5000).astype(np.uint8).tobytes() * 3
    assert _lzf.decompress(_lzf.compress(blob), len(blob)) == blob


def test_io_pcd_organized_with_nan_and_padding(tmp_path):
    pts = np.arange(24, dtype=np.float64).reshape(8, 3)
    pts[[2, 5]] = np.nan
    path = tmp_path / 'o.pcd'
    io.write_pcd(path, pts, organized_shape=(2, 4), dtype='float64')
    with pytest.warns(UserWarning, match='dropped 2 of 8 points'):
        c = io.read_cloud(path)
    assert c.organized_shape == (2, 4) and c.dropped == 2
    np.testing.assert_array_equal(c.index, [0, 1, 3, 4, 6, 7])
    full = io.read_cloud(path, keep_invalid=True)
    assert full.points.shape == (8, 3)
    # a padding field '_' and a multi-count field
    head = ('VERSION 0.7\nFIELDS x y z _ hist\nSIZE 4 4 4 1 4\nTYPE F F F U F\nCOUNT 1 1 1 4 3\n'
            'WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n')
    (tmp_path / 'p.pcd').write_text(head + '1 2 3 0 0 0 0 .1 .2 .3\n4 5 6 0 0 0 0 .4 .5 .6\n')
    p = io.read_cloud(tmp_path / 'p.pcd')
    np.testing.assert_array_equal(p.points, [[1, 2, 3], [4, 5, 6]])
    assert set(p.fields) == {'hist'} and p.fields['hist'].shape == (2, 3)


@pytest.mark.parametrize('ext,header,delim', [('.xyz', False, ' '), ('.csv', True, ','),
                                              ('.txt', True, ' ')])
def test_io_text_round_trip(tmp_path, cloud, ext, header, delim):
    pts, nrm, fields = cloud
    path = tmp_path / f'c{ext}'
    io.write_xyz(path, pts, normals=nrm, fields={'intensity': fields['intensity']} if header
                 else None, delimiter=delim, header=header)
    back = io.read_cloud(path)
    np.testing.assert_allclose(back.points, pts, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.normals, nrm, rtol=0, atol=1e-12)
    if header:
        np.testing.assert_allclose(back.fields['intensity'], fields['intensity'], rtol=1e-7)


def test_io_text_nan_rows_dropped_with_warning(tmp_path):
    (tmp_path / 'n.txt').write_text('# comment\n1 2 3\nnan 0 0\n4 5 inf\n7 8 9\n')
    with pytest.warns(UserWarning, match='dropped 2 of 4 points with NaN/inf'):
        c = io.read_cloud(tmp_path / 'n.txt')
    np.testing.assert_array_equal(c.points, [[1, 2, 3], [7, 8, 9]])
    assert c.dropped == 2


def test_io_kitti_bin_round_trip(tmp_path, cloud):
    pts, _, fields = cloud
    path = tmp_path / '000000.bin'
    io.write_kitti_bin(path, pts, intensity=fields['intensity'])
    assert path.stat().st_size == 16 * len(pts)
    back = io.read_cloud(path)
    np.testing.assert_array_equal(back.points, pts.astype(np.float32))
    np.testing.assert_array_equal(back.fields['intensity'], fields['intensity'])


def test_io_obj_round_trip_and_polygon_forms(tmp_path):
    mesh = io.read_mesh(BUNNY / 'reconstruction' / 'bun_zipper_res2.ply')
    path = tmp_path / 'b.obj'
    io.write_obj(path, mesh.vertices, mesh.faces)
    back = io.read_mesh(path)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_allclose(back.vertices, mesh.vertices, rtol=0, atol=1e-15)
    text = ('# quad with v/vt/vn forms and negative indices\nv 0 0 0\nv 1 0 0\nv 1 1 0\n'
            'v 0 1 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1 4/1/1\nv 0 0 1\nf -5//1 -4//1 -1//1\n'
            'g group\ns off\nf 2/1 3/1 5/1\n')
    (tmp_path / 'q.obj').write_text(text)
    m = io.read_mesh(tmp_path / 'q.obj')
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4], [1, 2, 4]])


@pytest.mark.parametrize('binary', [True, False])
def test_io_stl_round_trip(tmp_path, binary):
    mesh = ImplicitSurface.sphere(radius=1.0)
    # an icosahedron-like closed mesh from a convex hull of sphere samples
    pts = mesh.sample_points(0.3)
    hull = ConvexHull(pts)
    path = tmp_path / 's.stl'
    io.write_stl(path, pts, hull.simplices, binary=binary)
    back = io.read_mesh(path)
    assert back.faces.shape == hull.simplices.shape
    tri_in = np.sort(pts[hull.simplices].astype(np.float32 if binary else np.float64)
                     .reshape(-1, 9), axis=0)
    tri_out = np.sort(back.vertices[back.faces].reshape(-1, 9), axis=0)
    np.testing.assert_allclose(tri_out, tri_in, rtol=0, atol=1e-7 if binary else 1e-15)
    assert len(back.vertices) == len(np.unique(pts[np.unique(hull.simplices)], axis=0))


def test_io_transform_round_trip_and_3x4(tmp_path):
    T = make_transform(so3_exp(np.array([0.1, -0.4, 0.2])), [1.5, -2.0, 0.25])
    io.write_transform(tmp_path / 't.txt', T)
    np.testing.assert_array_equal(io.read_transform(tmp_path / 't.txt'), T)
    (tmp_path / 'k.txt').write_text(' '.join(f'{x:.17g}' for x in T[:3].ravel()) + '\n')
    np.testing.assert_allclose(io.read_transform(tmp_path / 'k.txt'), T, atol=1e-15)
    (tmp_path / 'c.txt').write_text('\n'.join(', '.join(str(x) for x in r) for r in T))
    np.testing.assert_allclose(io.read_transform(tmp_path / 'c.txt'), T, atol=1e-15)


def test_io_read_model_primitive_spec_and_write_cloud(tmp_path, cloud):
    m = io.read_model('cylinder:radius=0.2,axis=0;0;1')
    assert isinstance(m, ImplicitSurface)
    pts, nrm, fields = cloud
    for ext in ('.ply', '.pcd', '.xyz', '.csv', '.bin'):
        io.write_cloud(tmp_path / f'w{ext}', pts)
        np.testing.assert_allclose(io.read_points(tmp_path / f'w{ext}'), pts, atol=1e-5)


# -- errors ---------------------------------------------------------------------------------

def _write(tmp_path, name, content):
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode())
    return p


PCD_HEAD = ('VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\n'
            'HEIGHT 1\nPOINTS {n}\nDATA {mode}\n')


@pytest.mark.parametrize('name,content,message', [
    ('scan.pcd', PCD_HEAD.format(n=69088, mode='binary').encode() + b'\0' * 12000,
     'header says 69088 points but data holds 1000'),
    ('a.pcd', PCD_HEAD.format(n=3, mode='ascii') + '1 2 3\n4 5 6\n',
     'header says 3 points but data holds 2'),
    ('b.pcd', PCD_HEAD.format(n=2, mode='ascii') + '1 2 3\n4 5\n', 'line 2 has 2 values'),
    ('c.pcd', PCD_HEAD.format(n=2, mode='ascii') + '1 2 3\n4 5 x\n', 'non-numeric'),
    ('d.pcd', PCD_HEAD.format(n=2, mode='lzma'), "unknown PCD DATA type 'lzma'"),
    ('e.pcd', PCD_HEAD.format(n=2, mode='binary_compressed').encode() + b'\x05\0',
     'missing its size header'),
    ('f.pcd', PCD_HEAD.format(n=2, mode='binary_compressed').encode()
     + struct.pack('<II', 4, 24) + bytes([31, 0, 0, 0]),
     'corrupt binary_compressed data'),
    ('g.pcd', PCD_HEAD.format(n=2, mode='binary_compressed').encode()
     + struct.pack('<II', 4, 99) + b'\0\0\0\0', 'expands to 99 bytes'),
    ('h.pcd', 'VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n',
     '3 FIELDS but 2 SIZE'),
    ('i.pcd', 'VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\n', 'no DATA line'),
    ('j.pcd', 'hello world\n', 'not a PCD file'),
    ('k.pcd', PCD_HEAD.format(n=2, mode='binary').replace('POINTS 2', 'POINTS 5'),
     'POINTS 5 but WIDTH x HEIGHT'),
    ('l.pcd', PCD_HEAD.format(n=1, mode='ascii').replace('TYPE F F F', 'TYPE F F Q') + '1 2 3\n',
     'unsupported TYPE Q'),
    ('m.pcd', PCD_HEAD.format(n=1, mode='ascii').replace('FIELDS x y z', 'FIELDS a b c')
     + '1 2 3\n', 'no x/y coordinate fields'),
    ('e.ply', 'ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n'
     'property float z\nend_header\n0 0 0\n1 1 1\n', 'header says 3 vertices'),
    ('f.ply', 'ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n'
     'property float y\nproperty float z\nend_header\n' + 'abcd' * 5, 'malformed PLY'),
    ('g.ply', 'plyx\nformat ascii 1.0\nbogus\n', 'malformed PLY'),
    ('h.ply', 'PK\x03\x04 zip', 'not a PLY file'),
    ('i.ply', 'ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n'
     'property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n'
     '0 0 0\n3 0 1 2\n', 'face indices out of range'),
    ('j.ply', 'ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\n'
     'end_header\n3 0 1 2\n', 'no vertex element'),
    ('a.xyz', '1 2 3\n4 5 6 7\n', 'line 2 has 4 values, expected 3'),
    ('b.csv', 'x,y,z\n1,2,3\n4,abc,6\n', "line 3: 'abc' is not a number"),
    ('c.txt', 'a b c\n1 2 3\n', 'no x/y coordinate fields'),
    ('d.txt', '', 'empty file'),
    ('e.txt', 'x y z\n', 'header line but no data'),
    ('f.txt', '1\n2\n', '1 column'),
    ('g.xyz', b'\x00\x01\x02binary', 'binary data'),
    ('h.csv', 'x,y,z,nx\n1,2,3\n', 'header names 4 columns'),
    ('a.bin', b'\0' * 17, 'not a multiple of 16'),
    ('a.obj', 'v 0 0 0\nv 1 0 0\nf 1 2 3\n', 'line 3: bad \'f\' record (vertex index 3 out of'),
    ('b.obj', 'v 0 0\n', "line 1: bad 'v' record"),
    ('c.obj', 'v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n', 'index 0'),
    ('d.obj', '# nothing\n', 'no vertices'),
    ('a.stl', b'\0' * 80 + struct.pack('<I', 10) + b'\0' * 100, 'header says 10 triangles'),
    ('b.stl', 'solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n',
     'truncated ASCII STL'),
    ('c.stl', 'garbage', 'not an STL file'),
    ('scan.las', 'LASF', "unknown file type '.las'"),
])
def test_io_malformed_files_raise_clear_errors(tmp_path, name, content, message):
    path = _write(tmp_path, name, content)
    with pytest.raises(FileFormatError) as err:
        if name.endswith(('.obj', '.stl')) or name in ('i.ply',):
            io.read_mesh(path)
        else:
            io.read_cloud(path)
    text = str(err.value)
    assert message in text, text
    assert text.startswith(str(path)) and '\n' not in text


def test_io_missing_and_mesh_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match='nope.ply: no such file'):
        io.read_cloud(tmp_path / 'nope.ply')
    with pytest.raises(FileNotFoundError):
        io.read_model(tmp_path / 'nope.pcd')
    with pytest.raises(FileNotFoundError):
        io.read_transform(tmp_path / 'nope.txt')
    with pytest.raises(FileFormatError, match='has no faces'):
        io.read_mesh(BUNNY / 'bun000.ply')
    with pytest.raises(FileFormatError, match='not a mesh file type'):
        io.read_mesh(CAR / 'car_cloud401.csv')
    _write(tmp_path, 'allnan.xyz', 'nan nan nan\n')
    with pytest.warns(UserWarning), pytest.raises(FileFormatError, match='no valid points'):
        io.read_model(tmp_path / 'allnan.xyz')


@pytest.mark.parametrize('content,message', [
    ('1 0 0\n0 1 0\n0 0 1\n', 'found 9 numbers'),
    ('1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n', 'last row'),
    ('2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n', 'not a rigid transform'),
    ('-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n', 'not a rigid transform'),
    ('1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n', "line 3: 'x' is not a number"),
    ('1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n', 'NaN'),
])
def test_io_bad_transforms(tmp_path, content, message):
    path = _write(tmp_path, 'T.txt', content)
    with pytest.raises(FileFormatError, match=message):
        io.read_transform(path)
