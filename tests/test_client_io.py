"""``orbitgrasp_client.io``: real files of every format, written here and by other writers."""

from __future__ import annotations

import numpy as np
import pytest

from orbitgrasp_client.io import (
    PointCloud,
    depth_to_cloud,
    read_cloud,
    read_npy,
    read_npz,
    read_pcd,
    read_ply,
)
from orbitgrasp_client.robot import transform_points


@pytest.fixture()
def cloud():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.5, 0.5, (257, 3)).astype(np.float32)
    normals = rng.normal(size=(257, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return points, normals


def _ascii_rows(*columns) -> str:
    table = np.column_stack(columns)
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in table)


# --------------------------------------------------------------------------- PLY


def test_ascii_ply_with_normals_comments_and_faces(tmp_path, cloud):
    points, normals = cloud
    path = tmp_path / "c.ply"
    header = (
        "ply\nformat ascii 1.0\ncomment made by hand\nobj_info test\n"
        f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\nproperty uchar red\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    red = np.full(len(points), 200)
    path.write_text(header + _ascii_rows(points, normals, red) + "3 0 1 2\n")
    out = read_cloud(path)
    assert isinstance(out, PointCloud) and out.points.dtype == np.float64
    np.testing.assert_array_equal(out.points, points)
    np.testing.assert_array_equal(out.normals, normals)


def _binary_ply(points, extra_before=True, order="<", fmt="binary_little_endian") -> bytes:
    """A binary PLY assembled with numpy: a fixed-size element first, then vertices with
    doubles and a colour, then faces."""
    n = len(points)
    vertex = np.zeros(n, dtype=[("x", order + "f8"), ("y", order + "f8"), ("z", order + "f8"),
                                ("red", "u1"), ("intensity", order + "u2")])
    vertex["x"], vertex["y"], vertex["z"] = points.T
    vertex["red"], vertex["intensity"] = 7, 1000
    header = f"ply\nformat {fmt} 1.0\n"
    body = b""
    if extra_before:
        header += "element camera 2\nproperty float view_px\nproperty short id\n"
        body += np.zeros(2, dtype=[("view_px", order + "f4"), ("id", order + "i2")]).tobytes()
    header += (f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
               "property uchar red\nproperty ushort intensity\n"
               "element face 1\nproperty list uchar int vertex_indices\nend_header\n")
    face = np.array([3], "u1").tobytes() + np.array([0, 1, 2], order + "i4").tobytes()
    return header.encode() + body + vertex.tobytes() + face


@pytest.mark.parametrize("order, fmt", [("<", "binary_little_endian"), (">", "binary_big_endian")])
def test_binary_ply_assembled_with_numpy(tmp_path, cloud, order, fmt):
    points = cloud[0].astype(np.float64) + 1e-9  # doubles survive as doubles
    path = tmp_path / "b.ply"
    path.write_bytes(_binary_ply(points, order=order, fmt=fmt))
    out = read_ply(path)
    np.testing.assert_array_equal(out.points, points)
    assert out.normals is None


def test_ply_written_by_trimesh(tmp_path, cloud):
    trimesh = pytest.importorskip("trimesh")
    points = cloud[0]
    for encoding in ("binary", "ascii"):
        path = tmp_path / f"t-{encoding}.ply"
        path.write_bytes(trimesh.PointCloud(points).export(file_type="ply", encoding=encoding))
        out = read_cloud(path)
        np.testing.assert_allclose(out.points, points, rtol=0, atol=1e-7 if encoding == "ascii" else 0)


def test_bad_plys_are_clear_errors_naming_the_file(tmp_path, cloud):
    cases = {
        "notply.ply": b"solid x\n",
        "noend.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n",
        "nox.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\nend_header\n1\n",
        "short.ply": b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                     b"property float z\nend_header\n1 2 3\n",
        "trunc.ply": _binary_ply(cloud[0], extra_before=False)[:-200],
        "fmt.ply": b"ply\nformat binary_middle_endian 1.0\nend_header\n",
        "halfnormals.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                           b"property float z\nproperty float nx\nend_header\n1 2 3 0\n",
        "text.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                    b"property float z\nend_header\n1 two 3\n",
    }
    messages = {
        "notply.ply": "not a PLY", "noend.ply": "end_header", "nox.ply": "no x/y/z field",
        "short.ply": "declares 3 vertices", "trunc.ply": "truncated", "fmt.ply": "unsupported PLY format",
        "halfnormals.ply": "normals need all", "text.ply": "not a number",
    }  # fmt: skip
    for name, data in cases.items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(ValueError, match=messages[name]) as err:
            read_cloud(path)
        assert str(path) in str(err.value)
    with pytest.raises(ValueError, match="cannot read"):
        read_cloud(tmp_path / "missing.ply")
    with pytest.raises(ValueError, match="unknown cloud format"):
        read_cloud(tmp_path / "cloud.xyz")


# --------------------------------------------------------------------------- PCD


def _pcd_header(fields, sizes, types, counts, n, data, width=None, height=1) -> str:
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\n"
        f"COUNT {' '.join(map(str, counts))}\nWIDTH {width or n}\nHEIGHT {height}\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )


def test_ascii_pcd_with_normals_and_a_nan_point(tmp_path, cloud):
    points, normals = cloud
    points = points.copy()
    points[5] = np.nan  # an organised cloud's missing return
    fields = ["x", "y", "z", "rgb", "normal_x", "normal_y", "normal_z", "curvature"]
    header = _pcd_header(fields, [4] * 8, ["F"] * 8, [1] * 8, len(points), "ascii")
    rgb = np.zeros(len(points))
    text = _ascii_rows(points, rgb, normals, rgb)  # repr(nan) == "nan", as PCL writes it
    path = tmp_path / "a.pcd"
    path.write_text(header + text)
    out = read_pcd(path)
    keep = np.arange(len(points)) != 5
    np.testing.assert_array_equal(out.points, points[keep])
    np.testing.assert_array_equal(out.normals, normals[keep])
    raw = read_pcd(path, drop_nonfinite=False)
    assert len(raw.points) == len(points) and np.isnan(raw.points[5]).all()


def test_binary_pcd_assembled_with_numpy_with_padding_fields(tmp_path, cloud):
    points, normals = cloud
    n = len(points)
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_0", "<f4"),
                      ("normal_x", "<f4"), ("normal_y", "<f4"), ("normal_z", "<f4"), ("_1", "<f4"),
                      ("label", "<u4"), ("hist", "<f8", (3,))])
    rows = np.zeros(n, dtype)
    rows["x"], rows["y"], rows["z"] = points.T
    rows["normal_x"], rows["normal_y"], rows["normal_z"] = normals.T
    rows["label"], rows["hist"] = 9, 0.5
    header = _pcd_header(["x", "y", "z", "_", "normal_x", "normal_y", "normal_z", "_", "label", "hist"],
                         [4, 4, 4, 4, 4, 4, 4, 4, 4, 8], ["F"] * 8 + ["U", "F"], [1] * 9 + [3],
                         n, "binary")
    path = tmp_path / "b.pcd"
    path.write_bytes(header.encode() + rows.tobytes())
    out = read_cloud(path)
    np.testing.assert_array_equal(out.points, points)
    np.testing.assert_array_equal(out.normals, normals)


def test_pcd_refusals(tmp_path):
    header = _pcd_header(["x", "y", "z"], [4, 4, 4], ["F"] * 3, [1] * 3, 2, "binary_compressed")
    path = tmp_path / "c.pcd"
    path.write_bytes(header.encode() + b"\x00" * 16)
    with pytest.raises(ValueError, match="binary_compressed") as err:
        read_cloud(path)
    assert str(path) in str(err.value)
    trunc = tmp_path / "t.pcd"
    trunc.write_bytes(_pcd_header(["x", "y", "z"], [4, 4, 4], ["F"] * 3, [1] * 3, 10, "binary").encode() + b"\0" * 12)
    with pytest.raises(ValueError, match="truncated"):
        read_pcd(trunc)
    noxyz = tmp_path / "n.pcd"
    noxyz.write_text(_pcd_header(["a", "b"], [4, 4], ["F", "F"], [1, 1], 1, "ascii") + "1 2\n")
    with pytest.raises(ValueError, match="no x/y/z field"):
        read_pcd(noxyz)
    badtype = tmp_path / "f.pcd"
    badtype.write_text(_pcd_header(["x", "y", "z"], [2, 4, 4], ["F"] * 3, [1] * 3, 1, "ascii") + "1 2 3\n")
    with pytest.raises(ValueError, match="unsupported TYPE F SIZE 2"):
        read_pcd(badtype)
    count = tmp_path / "k.pcd"
    count.write_text(_pcd_header(["x", "y", "z"], [4, 4, 4], ["F"] * 3, [1] * 3, 3, "ascii") + "1 2 3\n")
    with pytest.raises(ValueError, match="declares 3 points"):
        read_pcd(count)


# --------------------------------------------------------------------------- numpy


def test_npz_and_npy(tmp_path, cloud):
    points, normals = cloud
    np.savez(tmp_path / "pn.npz", points=points, normals=normals, labels=np.arange(len(points)))
    out = read_cloud(tmp_path / "pn.npz")
    np.testing.assert_array_equal(out.points, points)
    np.testing.assert_array_equal(out.normals, normals)
    np.savez_compressed(tmp_path / "p.npz", points=points.astype(np.float64))
    assert read_npz(tmp_path / "p.npz").normals is None
    np.save(tmp_path / "p3.npy", points)
    np.save(tmp_path / "p6.npy", np.concatenate([points, normals], axis=1))
    assert read_npy(tmp_path / "p3.npy").normals is None
    six = read_cloud(tmp_path / "p6.npy")
    np.testing.assert_array_equal(six.points, points)
    np.testing.assert_array_equal(six.normals, normals)


def test_numpy_refusals_and_no_pickles(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match=r"obj\.npy") as err:
        read_npy(tmp_path / "obj.npy")
    assert "pickle" in str(err.value).lower()
    np.savez(tmp_path / "obj.npz", points=np.array([None, 1], dtype=object))
    with pytest.raises(ValueError, match=r"obj\.npz"):
        read_npz(tmp_path / "obj.npz")
    np.savez(tmp_path / "nokey.npz", xyz=np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"no 'points' array .*xyz"):
        read_npz(tmp_path / "nokey.npz")
    np.save(tmp_path / "shape.npy", np.zeros((5, 4)))
    with pytest.raises(ValueError, match=r"\(N, 3\) or \(N, 6\)"):
        read_npy(tmp_path / "shape.npy")
    np.savez(tmp_path / "mismatch.npz", points=np.zeros((5, 3)), normals=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="do not match"):
        read_npz(tmp_path / "mismatch.npz")
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(ValueError, match=r"junk\.npy"):
        read_npy(tmp_path / "junk.npy")
    np.save(tmp_path / "str.npy", np.array([["a", "b", "c"]]))
    with pytest.raises(ValueError, match="must be numbers"):
        read_npy(tmp_path / "str.npy")


# --------------------------------------------------------------------------- depth


def test_depth_to_cloud_reprojects_onto_the_pixels():
    h, w, fx, fy, cx, cy = 48, 64, 50.0, 55.0, 31.5, 24.2
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 1.5, (h, w)).astype(np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    depth[2, 2] = -1.0
    pts = depth_to_cloud(depth, fx, fy, cx, cy)
    assert pts.shape == (h * w - 3, 3)
    u = pts[:, 0] / pts[:, 2] * fx + cx  # x right
    v = pts[:, 1] / pts[:, 2] * fy + cy  # y down
    valid = np.flatnonzero(np.isfinite(depth.ravel()) & (depth.ravel() > 0))
    np.testing.assert_allclose(u, valid % w, atol=1e-9)
    np.testing.assert_allclose(v, valid // w, atol=1e-9)
    np.testing.assert_array_equal(pts[:, 2], depth.ravel()[valid].astype(np.float64))  # z forward
    near = depth_to_cloud(depth, fx, fy, cx, cy, min_depth=0.5, max_depth=1.0)
    assert len(near) and (near[:, 2] >= 0.5).all() and (near[:, 2] <= 1.0).all()
    t = np.eye(4)
    t[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]  # looking straight down from 1 m
    t[:3, 3] = [0.1, 0.2, 1.0]
    np.testing.assert_allclose(depth_to_cloud(depth, fx, fy, cx, cy, t_base_camera=t), transform_points(pts, t))


def test_integer_depth_needs_a_scale():
    mm = np.full((4, 5), 750, dtype=np.uint16)
    mm[0, 0] = 0
    with pytest.raises(ValueError, match="depth_scale"):
        depth_to_cloud(mm, 10, 10, 2, 2)
    pts = depth_to_cloud(mm, 10, 10, 2, 2, depth_scale=0.001)
    assert pts.shape == (19, 3) and np.allclose(pts[:, 2], 0.75)
    for bad in (np.zeros(5), np.zeros((2, 2), dtype=bool)):
        with pytest.raises(ValueError):
            depth_to_cloud(bad, 10, 10, 2, 2)
    with pytest.raises(ValueError, match="fx"):
        depth_to_cloud(np.ones((2, 2)), 0, 10, 1, 1)
