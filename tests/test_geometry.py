"""Input hygiene: loading, conversion, cleaning, normals, farthest point sampling."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from o3dskin.geometry import (GeometryError, GeometryFileNotFoundError, Shape, as_shape, clean,
                              farthest_point_sample, load_geometry, units_hint, vertex_normals)


def icosphere(level: int = 4, radius: float = 1.0, center=(0.0, 0.0, 0.0)):
    m = o3d.geometry.TriangleMesh.create_icosahedron().subdivide_midpoint(level)
    v = np.asarray(m.vertices)
    v = radius * v / np.linalg.norm(v, axis=1, keepdims=True) + np.asarray(center)
    return v, np.asarray(m.triangles).astype(np.int64)


def sphere_cloud(n: int, seed: int = 0, radius: float = 1.0, center=(0.0, 0.0, 0.0)):
    p = np.random.default_rng(seed).standard_normal((n, 3))
    return radius * p / np.linalg.norm(p, axis=1, keepdims=True) + np.asarray(center)


def signed_volume(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


# ----------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("ext", [".ply", ".obj", ".off", ".stl"])
def test_load_mesh_formats(tmp_path, ext):
    v, f = icosphere(2)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
    mesh.compute_vertex_normals()
    path = tmp_path / f"sphere{ext}"
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    s = load_geometry(path)
    assert s.is_mesh and s.n_faces == len(f)
    c = clean(s, min_points=10)
    assert c.n_points == len(v) and c.n_faces == len(f)  # STL's triangle soup is re-welded
    assert signed_volume(c.points, c.faces) > 0


@pytest.mark.parametrize("ext", [".pcd", ".xyz", ".ply"])
def test_load_point_cloud_formats(tmp_path, ext):
    p = sphere_cloud(500)
    path = tmp_path / f"cloud{ext}"
    assert o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)))
    s = load_geometry(path)
    assert not s.is_mesh and s.n_points == 500
    np.testing.assert_allclose(s.points, p, atol=1e-5)


def test_load_obj_quads_keeps_vertex_order(tmp_path):
    # a unit cube written with quads, 'v/vt/vn' tokens and negative (relative) indices
    cube = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    quads = [[1, 4, 3, 2], [5, 6, 7, 8], [1, 2, 6, 5], [2, 3, 7, 6], [3, 4, 8, 7], [4, 1, 5, 8]]
    lines = ["# cube", "o cube"] + [f"v {x} {y} {z}" for x, y, z in cube] + ["vt 0 0", "g side"]
    lines += [f"f {q[0]}/1 {q[1]}/1 {q[2]}/1 {q[3]}/1" for q in quads[:5]]
    lines += ["f " + " ".join(str(i - 9) for i in quads[5])]  # -8 .. -1
    (tmp_path / "cube.obj").write_text("\n".join(lines) + "\n")
    s = load_geometry(tmp_path / "cube.obj")
    assert s.n_points == 8 and s.n_faces == 12
    np.testing.assert_array_equal(s.points, cube)
    c = clean(s, min_points=8)
    assert signed_volume(c.points, c.faces) == pytest.approx(1.0)
    (tmp_path / "bad.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(GeometryError, match="out of range"):
        load_geometry(tmp_path / "bad.obj")


def test_load_numpy(tmp_path):
    v, f = icosphere(2)
    np.save(tmp_path / "p.npy", v)
    np.savez(tmp_path / "m.npz", points=v, faces=f)
    np.savez(tmp_path / "v.npz", vertices=v)
    assert load_geometry(tmp_path / "p.npy").n_points == len(v)
    m = load_geometry(tmp_path / "m.npz")
    assert m.is_mesh and m.n_faces == len(f)
    assert not load_geometry(tmp_path / "v.npz").is_mesh
    np.savez(tmp_path / "bad.npz", foo=v)
    with pytest.raises(GeometryError, match="no 'points'"):
        load_geometry(tmp_path / "bad.npz")


def test_load_errors(tmp_path):
    with pytest.raises(GeometryFileNotFoundError, match="no such file"):
        load_geometry(tmp_path / "missing.ply")
    with pytest.raises(FileNotFoundError):
        load_geometry(tmp_path / "missing.obj")
    (tmp_path / "a.docx").write_text("x")
    with pytest.raises(GeometryError, match="unknown geometry extension"):
        load_geometry(tmp_path / "a.docx")
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(GeometryError, match="empty"):
        load_geometry(tmp_path / "empty.ply")
    (tmp_path / "junk.ply").write_bytes(b"this is not a ply file\n\x00\x01\x02")
    with pytest.raises(GeometryError, match="could not read"):
        load_geometry(tmp_path / "junk.ply")
    (tmp_path / "junk.npy").write_bytes(b"nope")
    with pytest.raises(GeometryError, match="could not read"):
        load_geometry(tmp_path / "junk.npy")
    with pytest.raises(GeometryError, match="directory"):
        load_geometry(tmp_path)


# ----------------------------------------------------------------------------------------------
# conversion
# ----------------------------------------------------------------------------------------------
def test_as_shape_inputs():
    v, f = icosphere(2)
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
    tmesh = o3d.t.geometry.TriangleMesh.from_legacy(legacy)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(v))
    tpcd = o3d.t.geometry.PointCloud.from_legacy(pcd)
    for obj, mesh in [(legacy, True), (tmesh, True), (pcd, False), (tpcd, False), ((v, f), True), (v, False),
                      ({"vertices": v, "faces": f}, True), (v.tolist(), False)]:
        s = as_shape(obj)
        assert s.n_points == len(v) and s.is_mesh == mesh, type(obj)
        assert s.points.dtype == np.float64 and s.faces.dtype == np.int64
        np.testing.assert_allclose(s.points, v, atol=1e-6)
    s = as_shape(v, f)
    assert as_shape(s) is s and s.is_mesh
    np.testing.assert_array_equal(s.index_map, np.arange(len(v)))

    class Duck:
        vertices, faces = v, f
    assert as_shape(Duck()).is_mesh


def test_as_shape_errors():
    with pytest.raises(GeometryError, match=r"\(n, 3\)"):
        as_shape(np.zeros((10, 2)))
    v, f = icosphere(1)
    with pytest.raises(GeometryError, match="out of range"):
        as_shape(v, f + len(v))
    with pytest.raises(GeometryError, match="triangle"):
        as_shape(v, np.zeros((3, 4), np.int64))
    with pytest.raises(GeometryError, match="cannot interpret"):
        as_shape(object())


# ----------------------------------------------------------------------------------------------
# cleaning: errors
# ----------------------------------------------------------------------------------------------
def test_clean_rejects_bad_input():
    with pytest.raises(GeometryError, match="empty"):
        clean(np.zeros((0, 3)))
    p = sphere_cloud(300)
    p[7, 1] = np.nan
    p[9, 0] = np.inf
    with pytest.raises(GeometryError, match=r"2 of 300 points have NaN or infinite.*index 7"):
        clean(p)
    with pytest.raises(GeometryError, match="only 3 valid points"):
        clean(np.eye(3))
    with pytest.raises(GeometryError, match="identical"):
        clean(np.ones((200, 3)))
    line = np.outer(np.linspace(0, 1, 200), [1.0, 2.0, 3.0])
    with pytest.raises(GeometryError, match="collinear"):
        clean(line)
    v, f = icosphere(3)
    with pytest.raises(GeometryError, match="no valid"):
        clean((v, np.zeros((5, 3), np.int64)))
    with pytest.raises(ValueError, match="keep"):
        clean(v, keep="biggest")


def test_clean_drops_nonfinite_on_request():
    p = sphere_cloud(400)
    p[[5, 50]] = np.nan
    s = clean(p, nonfinite="drop")
    assert s.n_points == 398 and s.report["nonfinite_dropped"] == 2
    assert s.inverse_map[5] == -1 and s.inverse_map[50] == -1
    vals = s.scatter_to_input(np.arange(s.n_points, dtype=float))
    assert np.isnan(vals[5]) and vals[6] == s.inverse_map[6]
    np.testing.assert_allclose(s.points, p[s.index_map])


def test_two_far_bodies_raise_unless_keep_all():
    a = sphere_cloud(2000, seed=1)
    b = sphere_cloud(1500, seed=2, center=(6.0, 0.0, 0.0))
    with pytest.raises(GeometryError, match="two separate bodies"):
        clean(np.vstack([a, b]))
    s = clean(np.vstack([a, b]), keep="all")
    assert s.n_points == 3500 and s.report["components_kept"] == 2
    # meshes too
    v1, f1 = icosphere(3)
    v2, f2 = icosphere(3, center=(5.0, 0.0, 0.0))
    with pytest.raises(GeometryError, match="two separate bodies"):
        clean((np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)])))


def test_units_check_and_scale():
    v, f = icosphere(3, radius=900.0)  # a 1.8 m ball, in millimetres
    assert units_hint((v, f)) == pytest.approx(1800.0)
    with pytest.raises(GeometryError, match=r"millimetres or centimetres: pass scale=0.001"):
        clean((v, f))
    with pytest.raises(GeometryError, match=r"scale=0.01 "):
        clean((v / 10.0, f))
    with pytest.raises(GeometryError, match=r"scale=0.1 "):  # decimetres
        clean((v / 100.0, f))
    s = clean((v, f), scale=0.001)
    assert s.report["height"] == pytest.approx(1.8) and units_hint(s) == pytest.approx(1.8)
    assert clean((v, f), check_units=False).n_points == len(v)


# ----------------------------------------------------------------------------------------------
# cleaning: repairs
# ----------------------------------------------------------------------------------------------
def test_duplicate_vertices_are_merged():
    v, f = icosphere(3)
    soup = v[f].reshape(-1, 3)  # STL-like: 3 private vertices per triangle
    soup_f = np.arange(len(soup)).reshape(-1, 3)
    s = clean((soup, soup_f))
    assert s.n_points == len(v) and s.n_faces == len(f)
    assert s.report["duplicates_merged"] == len(soup) - len(v)
    # every input vertex maps onto a kept vertex at the same place
    np.testing.assert_allclose(s.points[s.inverse_map], soup, atol=1e-12)
    np.testing.assert_allclose(s.points, soup[s.index_map])
    # near duplicates (below the relative tolerance) too
    jitter = soup + 1e-9 * np.random.default_rng(0).standard_normal(soup.shape)
    assert clean((jitter, soup_f)).n_points == len(v)


def test_degenerate_duplicate_faces_and_unreferenced_vertices():
    v, f = icosphere(3)
    v2 = np.vstack([v, [[3.0, 3.0, 3.0]]])  # unreferenced
    bad = np.array([[0, 0, 1], [2, 2, 2]])
    dup = f[:10][:, [1, 2, 0]]  # same triangles, rotated
    flipped_dup = f[10:15][:, [0, 2, 1]]
    s = clean((v2, np.vstack([f, bad, dup, flipped_dup])))
    assert s.n_faces == len(f) and s.n_points == len(v)
    r = s.report
    assert r["degenerate_faces_dropped"] == 2 and r["duplicate_faces_dropped"] == 15
    assert r["unreferenced_vertices_dropped"] == 1
    assert s.inverse_map[len(v)] >= 0  # the stray vertex maps to its nearest kept vertex


def test_mesh_floating_island_dropped():
    v1, f1 = icosphere(4)
    v2, f2 = icosphere(2, radius=0.1, center=(3.0, 0.0, 0.0))
    s = clean((np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)])))
    assert s.n_points == len(v1) and s.n_faces == len(f1)
    assert s.report["islands_dropped"] == 1 and s.report["island_points_dropped"] == len(v2)
    # island vertices scatter to their nearest kept vertex
    near = s.points[s.inverse_map[len(v1):]]
    assert np.all(near[:, 0] > 0.9)


def test_point_cloud_outlier_island_dropped():
    body = sphere_cloud(3000)
    junk = sphere_cloud(60, seed=5, radius=0.05, center=(0.0, 4.0, 0.0))
    s = clean(np.vstack([body, junk]))
    assert s.n_points == 3000 and s.report["island_points_dropped"] == 60


def test_dropped_cloud_points_map_to_their_nearest_kept_point():
    """A dropped island's points scatter to their nearest kept point: found among their nearest neighbours where
    one is kept (a 5-point island), by a search of the kept points where none is (a 60-point one)."""
    body = sphere_cloud(3000)
    small = sphere_cloud(5, seed=6, radius=0.01, center=(0.0, 3.0, 0.0))
    large = sphere_cloud(60, seed=5, radius=0.05, center=(0.0, -4.0, 0.0))
    p = np.vstack([body, small, large])
    s = clean(p)
    assert s.n_points == 3000 and s.report["island_points_dropped"] == 65
    lost = np.arange(3000, 3065)
    d2 = ((p[lost][:, None, :] - s.points[None, :, :]) ** 2).sum(-1)
    assert np.array_equal(s.inverse_map[lost], d2.argmin(1))


def test_touching_comparable_parts_are_kept():
    # a body made of two overlapping closed surfaces (e.g. a separate head): both kept
    v1, f1 = icosphere(3)
    v2, f2 = icosphere(3, radius=0.8, center=(1.5, 0.0, 0.0))
    s = clean((np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)])))
    assert s.report["components_kept"] == 2 and s.n_points == len(v1) + len(v2)


def test_mesh_reoriented_outward():
    v, f = icosphere(3)
    s = clean((v, f[:, [0, 2, 1]]))  # inside-out input
    assert s.report["components_flipped_outward"] == 1
    assert signed_volume(s.points, s.faces) > 0
    assert np.all(np.einsum("ij,ij->i", s.normals, s.points) > 0.99)
    # a few inconsistently wound faces are repaired
    f2 = f.copy()
    f2[::7] = f2[::7][:, [0, 2, 1]]
    s2 = clean((v, f2))
    assert np.all(np.einsum("ij,ij->i", face_n(s2.points, s2.faces), s2.points[s2.faces].mean(1)) > 0)
    # an open mesh (a hemisphere shell) by the centroid vote
    keep = v[f].mean(1)[:, 1] > -0.3
    s3 = clean((v, f[keep][:, [0, 2, 1]]))
    assert np.mean(np.einsum("ij,ij->i", s3.normals, s3.points) > 0) > 0.99


def face_n(v, f):
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def test_point_cloud_normals_outward_sphere():
    p = sphere_cloud(4000)
    s = clean(p)
    d = np.einsum("ij,ij->i", s.normals, s.points)
    assert np.all(d > 0.9)
    # given inside-out normals are flipped globally
    s2 = clean(Shape(p, normals=-p))
    assert s2.report["normals"] == "from input" and s2.report.get("normals_flipped_outward")
    assert np.all(np.einsum("ij,ij->i", s2.normals, s2.points) > 0.99)


def test_point_cloud_normals_outward_torus():
    # a non-convex shape: a torus of radii 1 and 0.3
    rng = np.random.default_rng(3)
    u, w = rng.uniform(0, 2 * np.pi, (2, 6000))
    R, r = 1.0, 0.3
    p = np.stack([(R + r * np.cos(w)) * np.cos(u), r * np.sin(w), (R + r * np.cos(w)) * np.sin(u)], 1)
    true_n = np.stack([np.cos(w) * np.cos(u), np.sin(w), np.cos(w) * np.sin(u)], 1)
    s = clean(p)
    assert np.mean(np.einsum("ij,ij->i", s.normals, true_n[s.index_map]) > 0) > 0.99


@pytest.mark.slow
def test_large_point_cloud_normals_outward():
    p = sphere_cloud(120_000, seed=4) * [1.0, 1.6, 0.5]
    s = clean(p)
    true_n = s.points / np.array([1.0, 1.6, 0.5]) ** 2
    assert np.mean(np.einsum("ij,ij->i", s.normals, true_n) > 0) > 0.995


def test_dense_cloud_normals_from_voxel_centroids():
    """Above 120k points the 16 nearest span a few millimetres, where the noise decides the tangent plane: the
    normals come from the centroids of ~60k voxels (each averaging its points' noise), each point taking its
    nearest centroid's; better than from every point's own neighbours, and than from one point per voxel."""
    from scipy.spatial import cKDTree

    from o3dskin.geometry import _knn, _voxel_representatives, estimate_point_normals

    rng = np.random.default_rng(5)
    true_n = sphere_cloud(150_000, seed=5)
    p = 0.3 * true_n + rng.normal(0.0, 0.0015, true_n.shape)  # a 30 cm ball, 1.5 mm noise
    s = clean(p)
    assert "centroids" in s.report["normals"]

    def angles(n, signed=True):
        c = np.einsum("ij,ij->i", n, true_n[s.index_map])
        return np.degrees(np.arccos(np.clip(c if signed else np.abs(c), -1, 1)))

    angle = angles(s.normals)
    direct = estimate_point_normals(s.points, _knn(s.points, 16)[1])
    R = s.points[_voxel_representatives(s.points, 60_000)]
    one = estimate_point_normals(R, _knn(R, 16)[1])[cKDTree(R).query(s.points)[1]]
    assert np.all(angle < 90.0)  # outward everywhere
    a_one, a_direct = angles(one, False), angles(direct, False)
    # measured: median 3.1 / 3.6 / 6.0 degrees (centroids / one point per voxel / every point's own), beyond 10
    # degrees 0.35% / 0.99% / 17.7%
    assert np.median(angle) < np.median(a_one) < 0.75 * np.median(a_direct)
    assert np.mean(angle > 10.0) < 0.5 * np.mean(a_one > 10.0), (np.mean(angle > 10.0), np.mean(a_one > 10.0))


def test_coherent_queries_answer_like_the_tree():
    from scipy.spatial import cKDTree

    from o3dskin.geometry import _COHERENT_FROM, _query_coherent

    rng = np.random.default_rng(6)
    pts, q = rng.random((30_000, 3)), rng.random((_COHERENT_FROM + 10_000, 3))  # (the coherent order's path)
    tree = cKDTree(pts)
    for k in (1, 5):
        d0, i0 = tree.query(q, k=k)
        d1, i1 = _query_coherent(tree, q, k)
        assert np.array_equal(d0, d1) and np.array_equal(i0, i1)


def test_self_queries_in_the_trees_order_answer_like_the_tree():
    """Every point's nearest neighbours asked in the tree's leaf order: the same distances and indices as
    asked in the points' own order (and ``_knn`` leaves each point itself out)."""
    from scipy.spatial import cKDTree

    from o3dskin.geometry import _knn, _query_self

    pts = sphere_cloud(20_000, seed=4)
    tree = cKDTree(pts)
    assert not np.array_equal(tree.indices, np.arange(len(pts)))  # (another order)
    for k in (1, 11):
        d0, i0 = tree.query(pts, k=k)
        for d1, i1 in (_query_self(pts, k, tree), _query_self(pts, k)):  # (its own tree: a sliding-midpoint one)
            assert np.array_equal(d0, d1) and np.array_equal(i0, i1)
    d, i = _knn(pts, 6)
    assert i.shape == (len(pts), 6) and not np.any(i == np.arange(len(pts))[:, None]) and np.all(d > 0)


def test_voxel_representatives_are_each_voxels_point_nearest_its_centre():
    """One point per occupied voxel, the one nearest the voxel's centre, the lowest index among equally near
    ones (a lattice's points tie): the same as sorting by (voxel, distance, index)."""
    from o3dskin.geometry import _voxel_keys, _voxel_representatives

    rng = np.random.default_rng(8)
    lattice = np.stack(np.meshgrid(*[np.arange(12.0)] * 3, indexing="ij"), -1).reshape(-1, 3) * 0.01
    for P in (sphere_cloud(20_000, seed=8), np.vstack([lattice, lattice[rng.permutation(len(lattice))[:500]]])):
        for target in (300, 1000):
            keys, q, lo, h = _voxel_keys(P, target)
            dist = np.einsum("ij,ij->i", P - (lo + (q + 0.5) * h), P - (lo + (q + 0.5) * h))
            order = np.lexsort((np.arange(len(P)), dist, keys))
            first = np.r_[True, keys[order][1:] != keys[order][:-1]]
            got = _voxel_representatives(P, target)
            assert np.array_equal(got, np.sort(order[first]))
            assert len(got) == len(np.unique(keys)) >= target


def test_point_cloud_components_of_islands():
    """Three spheres apart and a scatter of lone points: each sphere one component, each lone point its own; the
    labels those of the radius-limited neighbour graph's components (numbered by their first point)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    from o3dskin.geometry import _knn, point_cloud_components

    rng = np.random.default_rng(9)
    P = np.vstack([sphere_cloud(3000, seed=s, radius=0.3, center=(2.0 * s, 0.0, 0.0)) for s in range(3)]
                  + [rng.uniform(10.0, 20.0, (5, 3))])
    P = P[rng.permutation(len(P))]
    count, labels, radius = point_cloud_components(P)
    assert count == 3 + 5
    d, i = _knn(P, 10)
    keep = d <= radius
    ref = connected_components(sp.coo_matrix((np.ones(keep.sum()), (np.repeat(np.arange(len(P)), 10)[keep.ravel()],
                                                                   i[keep])), shape=(len(P), len(P))),
                               directed=False)[1]
    assert np.array_equal(labels, ref)
    assert sorted(np.bincount(labels))[-3:] == [3000, 3000, 3000]


def test_row_dots_and_norms_are_numpys_to_the_bit():
    from o3dskin.geometry import _cross, _rowdot, _rownorm

    rng = np.random.default_rng(11)
    for dt in (np.float64, np.float32):
        a, b = rng.normal(size=(7000, 3)).astype(dt), rng.normal(size=(7000, 3)).astype(dt) * 1e-3
        assert np.array_equal(_rowdot(a, b), np.sum(a * b, 1)) and _rowdot(a, b).dtype == dt
        assert np.array_equal(_rownorm(a), np.linalg.norm(a, axis=1)) and _rownorm(b).dtype == dt
        x, y = a[::3][:2000], b[2::3][:2000]
        assert np.array_equal(_rowdot(x, y), np.sum(x * y, 1))  # (strided rows)
        assert np.array_equal(_cross(a, b), np.cross(a, b)) and _cross(a, b).dtype == dt
        A, B = a[:40, None, :], b[None, :7, :]  # (broadcasting)
        assert np.array_equal(_cross(A, B), np.cross(A, B))


def test_lo_hi_are_the_columns_least_and_greatest():
    from o3dskin.geometry import _lo_hi

    rng = np.random.default_rng(10)
    for X in (rng.normal(size=(5000, 3)), rng.integers(-9, 9, (3000, 3)), rng.normal(size=(10, 3)),
              rng.normal(size=(4000, 3))[::2]):
        lo, hi = _lo_hi(X)
        assert np.array_equal(lo, X.min(0)) and np.array_equal(hi, X.max(0)) and lo.dtype == X.dtype


def test_point_cloud_duplicates_merged_even_in_a_big_cluster():
    """A cloud's duplicates come from its nearest-neighbour search (itself and 16 more); a point repeated more
    often than that sends the merge to the full radius search."""
    p = sphere_cloud(5000, seed=7)
    jit = np.random.default_rng(7).standard_normal
    twins = p[:100] + 1e-9 * jit((100, 3))
    crowd = p[200] + 1e-9 * jit((30, 3))
    s = clean(np.vstack([p, twins, crowd]))
    assert s.n_points == 5000 and s.report["duplicates_merged"] == 130
    np.testing.assert_allclose(s.points[s.inverse_map[5000:5100]], p[:100], atol=1e-8)


def test_body_point_cloud_normals_mostly_outward():
    template = pytest.importorskip("o3dskin.template")
    T = template.load_template()
    body = clean((T.vertices, T.faces))
    assert body.report["components_kept"] == 1 and body.n_points == len(T.vertices)
    pc = body.to_open3d().sample_points_uniformly(30000, use_triangle_normal=True)
    s = clean(pc)
    agree = np.einsum("ij,ij->i", s.normals, np.asarray(pc.normals)[s.index_map]) > 0
    assert agree.mean() > 0.95  # the mouth and eye cavities of the template are the hard part


def test_clean_twice_keeps_bookkeeping():
    v, f = icosphere(3)
    soup = v[f].reshape(-1, 3)
    soup_f = np.arange(len(soup)).reshape(-1, 3)
    s1 = clean((soup, soup_f))
    s2 = clean(s1)
    assert s2.n_input == len(soup)
    np.testing.assert_allclose(s2.points[s2.inverse_map], soup, atol=1e-12)
    np.testing.assert_allclose(s2.points, soup[s2.index_map])


def test_vertex_normals_helper():
    v, f = icosphere(3)
    n = vertex_normals(v, f)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.all(np.einsum("ij,ij->i", n, v) > 0.99)


# ----------------------------------------------------------------------------------------------
# farthest point sampling
# ----------------------------------------------------------------------------------------------
def test_farthest_point_sample_exact():
    p = sphere_cloud(5000)
    a = farthest_point_sample(p, 200, seed=0)
    assert len(np.unique(a)) == 200
    np.testing.assert_array_equal(a, farthest_point_sample(p, 200, seed=0))
    assert not np.array_equal(a, farthest_point_sample(p, 200, seed=1))
    # evenly spread: the smallest pairwise gap beats a random sample's by far
    from scipy.spatial import cKDTree
    gap = cKDTree(p[a]).query(p[a], k=2)[0][:, 1].min()
    rnd = np.random.default_rng(0).choice(5000, 200, replace=False)
    assert gap > 3 * cKDTree(p[rnd]).query(p[rnd], k=2)[0][:, 1].min()
    # covering radius close to optimal for a sphere (area 4 pi over 200 discs)
    cover = cKDTree(p[a]).query(p)[0].max()
    assert cover < 2.5 * np.sqrt(4 * np.pi / 200 / np.pi)
    assert len(farthest_point_sample(p[:50], 80)) == 50
    with pytest.raises(ValueError):
        farthest_point_sample(np.zeros((5, 2)), 2)


def test_farthest_point_sample_large_is_spread():
    p = sphere_cloud(300_000, seed=2)
    a = farthest_point_sample(p, 4000)
    assert len(np.unique(a)) == 4000
    from scipy.spatial import cKDTree
    cover = cKDTree(p[a]).query(p[::10])[0].max()
    assert cover < 2.5 * np.sqrt(4 * np.pi / 4000 / np.pi)


def test_as_shape_points_with_empty_faces():
    v, _ = icosphere(1)
    s = as_shape((v, []))
    assert not s.is_mesh and s.n_points == len(v)


def test_modular_body_parts_kept_tiny_inner_parts_dropped():
    body_v, body_f = icosphere(4)
    arm_v, arm_f = icosphere(3, radius=0.35, center=(1.2, 0.0, 0.0))  # a separate touching piece (~12 %)
    eye_v, eye_f = icosphere(2, radius=0.05, center=(0.0, 0.0, 0.9))  # inside the body, < 1 % of its area
    far_v, far_f = icosphere(2, radius=0.1, center=(0.0, 5.0, 0.0))   # floating debris
    parts = [(body_v, body_f), (arm_v, arm_f), (eye_v, eye_f), (far_v, far_f)]
    off = np.cumsum([0] + [len(v) for v, _ in parts])
    V = np.vstack([v for v, _ in parts])
    F = np.vstack([f + o for (_, f), o in zip(parts, off)])
    s = clean((V, F))
    assert s.n_points == len(body_v) + len(arm_v)
    assert s.report["parts_kept"] == 2 and s.report["small_parts_dropped"] == 1
    assert s.report["islands_dropped"] == 2
    # dropped eye vertices scatter onto the nearest body vertex
    eye_to = s.points[s.inverse_map[off[2]:off[3]]]
    assert np.all(np.linalg.norm(eye_to, axis=1) > 0.99)


def test_load_a_rigged_glb_target():
    # a skinned character as a target file: its mesh (bind pose), for rig("x.glb") and the CLI alike
    from pathlib import Path

    sh = load_geometry(Path(__file__).parent / "data" / "CesiumMan.glb")
    assert sh.is_mesh and sh.n_points > 1000 and len(sh.faces) > 1000
    assert np.all(np.isfinite(sh.points))


def test_cloud_normals_oriented_outward_above_the_orientation_sample():
    """Above 12k points the normals are oriented on a voxel subsample and every point follows a sample point:
    still outward everywhere; ``rows=`` gives those rows' normals."""
    from o3dskin.geometry import _knn, estimate_point_normals

    rng = np.random.default_rng(8)
    true_n = sphere_cloud(20_000, seed=8)
    p = 0.3 * true_n * (1.0 + 0.3 * true_n[:, :1]) + rng.normal(0.0, 0.001, true_n.shape)  # an egg
    forked = clean(p)
    assert forked.n_points > 12_000
    assert np.mean(np.einsum("ij,ij->i", forked.normals, true_n[forked.index_map]) > 0) > 0.99  # oriented, outward
    nb = _knn(forked.points, 16)[1]
    nb = np.hstack([np.arange(len(nb))[:, None], nb])
    rows = rng.choice(len(nb), 500, replace=False)
    assert np.array_equal(estimate_point_normals(forked.points, nb, rows=rows),
                          estimate_point_normals(forked.points, nb)[rows])


def test_pca_normals_on_two_threads_are_the_one_thread_ones(monkeypatch):
    """Above _NORMALS_SPLIT points the PCA normals are computed in two halves on two threads: the same values
    (and the halves really are used: a split below the size asked for is seen)."""
    import o3dskin.geometry as geometry_mod
    from o3dskin.geometry import _knn, estimate_point_normals

    p = sphere_cloud(3000, seed=2) * np.array([0.3, 0.9, 0.2])
    nb = _knn(p, 12)[1]
    nb = np.hstack([np.arange(len(nb))[:, None], nb])
    calls = []
    one = geometry_mod._pca_normals

    def counted(points, neighbours, idx, chunk):
        calls.append(len(idx))
        return one(points, neighbours, idx, chunk)

    monkeypatch.setattr(geometry_mod, "_pca_normals", counted)
    monkeypatch.setattr(geometry_mod, "_NORMALS_SPLIT", 10 ** 9)
    single = estimate_point_normals(p, nb, chunk=700)
    assert calls == [3000]
    monkeypatch.setattr(geometry_mod, "_NORMALS_SPLIT", 1000)
    calls.clear()
    split = estimate_point_normals(p, nb, chunk=700)
    assert sorted(calls) == [1500, 1500]
    assert np.array_equal(split, single)


def test_smallest_eigenvectors_match_eigh():
    """The closed-form smallest eigenvector of symmetric 3x3 matrices (the PCA normals' solver): the direction
    numpy's eigh gives wherever the smallest eigenvalue is separated, unit length, an eigenvector of a repeated
    smallest eigenvalue otherwise (identity, zero, rank-one and flat covariances included)."""
    from o3dskin.geometry import smallest_eigenvectors

    rng = np.random.default_rng(3)
    X = rng.normal(size=(20000, 3, 3))
    X = X + np.transpose(X, (0, 2, 1))
    # covariance-like ones too: flat neighbourhoods (one tiny eigenvalue), thin ones, scales from 1e-8 to 1e2
    Y = rng.normal(size=(20000, 17, 3)) * rng.uniform(0.0, 1.0, (20000, 1, 3)) ** 3
    Y *= 10.0 ** rng.uniform(-4, 1, (20000, 1, 1))
    C = np.concatenate([X, np.einsum("nki,nkj->nij", Y, Y)])
    w, V = np.linalg.eigh(C)
    v = smallest_eigenvectors(C[:, 0, 0], C[:, 1, 1], C[:, 2, 2], C[:, 0, 1], C[:, 0, 2], C[:, 1, 2])
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0)
    gap = (w[:, 1] - w[:, 0]) / np.maximum(np.abs(w).max(1), 1e-300)
    sep = gap > 1e-4
    assert sep.mean() > 0.95
    assert np.all(np.abs(np.sum(v[sep] * V[sep, :, 0], 1)) > 1.0 - 1e-9)
    # everywhere: an eigenvector of the smallest eigenvalue, to rounding of the matrix's scale
    res = np.einsum("nij,nj->ni", C, v) - w[:, :1] * v
    assert np.all(np.linalg.norm(res, axis=1) <= 1e-6 * np.abs(w).max(1) + 1e-300)
    for M, plane in ((np.eye(3), None), (np.zeros((3, 3)), None), (np.diag([1.0, 1.0, 0.0]), [0, 0, 1]),
                     (np.diag([0.0, 2.0, 2.0]), [1, 0, 0]), (np.diag([2.0, 1.0, 1.0]), "yz"),
                     (np.outer([1.0, 2.0, 2.0], [1.0, 2.0, 2.0]), "perp")):
        u = smallest_eigenvectors(*[np.array([M[i, j]]) for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))])[0]
        assert np.isclose(np.linalg.norm(u), 1.0)
        if plane == "yz":
            assert abs(u[0]) < 1e-9
        elif plane == "perp":
            assert abs(u @ [1.0, 2.0, 2.0]) < 1e-9
        elif plane is not None:
            assert abs(abs(u @ plane) - 1.0) < 1e-12


def _shell(n, axes, seed):
    u = np.random.default_rng(seed).standard_normal((n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    nrm = u / axes
    return u * axes, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def test_orient_normals_does_not_cross_a_thin_gap():
    """A flat closed shell 4 cm thick (the two faces ~5 sample spacings apart: an arm against the torso): the
    spanning tree's edges across the gap leave the tangent planes and cost more, so the orientation stays on its
    side; without that cost (Hoppe's plain |n_i . n_j|) it crosses and half the normals point inward."""
    from o3dskin.geometry import _knn, estimate_point_normals, orient_normals

    rng = np.random.default_rng(3)
    p, true_n = _shell(8000, np.array([0.3, 0.3, 0.02]), 1)
    p = p + rng.normal(0.0, 0.0005, p.shape)
    nb = _knn(p, 16)[1]
    n0 = estimate_point_normals(p, nb) * rng.choice([-1.0, 1.0], (len(p), 1))  # any signs
    out = orient_normals(p, n0, nb[:, :10])
    assert np.mean(np.einsum("ij,ij->i", out, true_n) > 0) > 0.97
    plain = orient_normals(p, n0, nb[:, :10], off_plane=0.0)
    assert np.mean(np.einsum("ij,ij->i", plain, true_n) > 0) < 0.9
    assert np.array_equal(np.abs(out), np.abs(n0))  # signs changed only


def test_outside_evidence_reads_which_way_is_out():
    """A closed noisy shell: most points are told outward for their outward normal (and inward for the flipped
    one), almost never wrong (measured 73%, none wrong); an open half-shell lets the outside in on both sides:
    hardly any evidence, none wrong (an earlier rule, inward wherever the outward probe was not outside, was
    wrong for 8.5% of the dome)."""
    from o3dskin.geometry import outside_evidence

    rng = np.random.default_rng(7)
    p, true_n = _shell(6000, np.array([0.3, 0.2, 0.12]), 5)
    p = p + rng.normal(0.0, 0.001, p.shape)
    ev = outside_evidence(p, true_n)
    assert np.mean(ev == 1) > 0.6 and np.mean(ev == -1) < 0.005, (np.mean(ev == 1), np.mean(ev == -1))
    assert np.array_equal(outside_evidence(p, -true_n), -ev)
    half = p[:, 2] > 0.03
    ev_open = outside_evidence(p[half], true_n[half])
    assert np.mean(ev_open != 0) < 0.2 and np.mean(ev_open == -1) < 0.01


def test_the_outside_of_a_voxel_grid_is_what_reaches_its_border():
    """The free voxels connected to the grid's border through shared faces, as a breadth-first flood fill finds
    them: random grids of every density (winding free paths), a closed box's inside left out, edge and corner
    contacts not joining."""
    from collections import deque

    from o3dskin.geometry import _outside_of

    def flood(free):
        out = np.zeros(free.shape, bool)
        todo = deque(tuple(v) for v in np.argwhere(free)
                     if any(c in (0, d - 1) for c, d in zip(v, free.shape)))
        for v in todo:
            out[v] = True
        while todo:
            v = todo.popleft()
            for ax in range(3):
                for step in (-1, 1):
                    w = list(v)
                    w[ax] += step
                    w = tuple(w)
                    if 0 <= w[ax] < free.shape[ax] and free[w] and not out[w]:
                        out[w] = True
                        todo.append(w)
        return out

    rng = np.random.default_rng(3)
    for density in (0.25, 0.35, 0.5, 0.7, 0.95):
        free = rng.random((9, 11, 7)) < density
        assert np.array_equal(_outside_of(free), flood(free)), density
    box = np.ones((8, 8, 8), bool)
    box[2:6, 2:6, 2:6] = False  # a closed wall ...
    box[3:5, 3:5, 3:5] = True  # ... around an inside
    out = _outside_of(box)
    assert out[0, 0, 0] and not out[3:5, 3:5, 3:5].any() and out.sum() == box.sum() - 8
    diag = np.zeros((3, 3, 3), bool)
    diag[0, 0, 0] = diag[1, 1, 1] = True  # a corner contact only: the centre stays enclosed
    assert np.array_equal(_outside_of(diag), diag & ~np.pad(np.ones((1, 1, 1), bool), 1))
    assert not _outside_of(np.zeros((4, 4, 4), bool)).any() and _outside_of(np.ones((4, 4, 4), bool)).all()


def test_orient_normals_by_evidence_outweighs_wrong_votes():
    """Evidence for half the points, 15% of it wrong: the signed-Laplacian solve still turns (nearly) every
    normal outward (a vote is outweighed by its neighbours'); no evidence at all: the tree's own answer."""
    from o3dskin.geometry import _knn, estimate_point_normals, orient_normals

    rng = np.random.default_rng(8)
    p, true_n = _shell(6000, np.array([0.3, 0.2, 0.12]), 6)
    p = p + rng.normal(0.0, 0.001, p.shape)
    nb = _knn(p, 16)[1]
    n0 = estimate_point_normals(p, nb) * rng.choice([-1.0, 1.0], (len(p), 1))
    truth = np.sign(np.einsum("ij,ij->i", n0, true_n))
    ev = truth * np.where(rng.random(len(p)) < 0.15, -1.0, 1.0) * (rng.random(len(p)) < 0.5)
    out = orient_normals(p, n0, nb[:, :10], evidence=ev)
    assert np.mean(np.einsum("ij,ij->i", out, true_n) > 0) > 0.99
    assert np.array_equal(np.abs(out), np.abs(n0))
    assert np.array_equal(orient_normals(p, n0, nb[:, :10], evidence=np.zeros(len(p))),
                          orient_normals(p, n0, nb[:, :10]))
    with pytest.raises(GeometryError, match="evidence"):
        orient_normals(p, n0, nb[:, :10], evidence=np.zeros(5))


def test_clean_orients_cloud_normals_by_the_outside_not_a_wrong_vote(monkeypatch):
    """The tree's orientation is turned outward by a vote of the extreme points, which can be wrong (a clothed
    character's cloud: the vote said outward, 83% of the normals pointed in). With a vote made to lie, the tree
    alone turns every normal inward; the default orientation reads the cloud's outside and stays outward."""
    import o3dskin.geometry as geometry_mod

    rng = np.random.default_rng(9)
    p, true_n = _shell(20000, np.array([0.3, 0.5, 0.15]), 3)
    p = p + rng.normal(0.0, 0.001, p.shape)
    real = geometry_mod._outward_vote
    monkeypatch.setattr(geometry_mod, "_outward_vote", lambda P, N: -real(P, N))  # (says in for out)
    for orientation, low, high in (("tree", 0.0, 0.05), ("outside", 0.97, 1.0)):
        s = clean(p, orientation=orientation)
        agree = np.mean(np.einsum("ij,ij->i", s.normals, true_n[s.index_map]) > 0)
        assert low <= agree <= high, (orientation, agree)
    assert clean(p).report["outside_evidence"] > 0.3
    with pytest.raises(ValueError, match="orientation"):
        clean(p, orientation="vote")


def test_orient_normals_turns_each_part_outward():
    """Two separate spheres (no graph edge between them): each turned outward on its own."""
    from o3dskin.geometry import _knn, estimate_point_normals, orient_normals

    rng = np.random.default_rng(4)
    a, b = sphere_cloud(3000, seed=1), sphere_cloud(2000, seed=2)
    p = np.vstack([0.3 * a, 0.2 * b + [2.0, 0.0, 0.0]])
    true_n = np.vstack([a, b])
    nb = _knn(p, 16)[1]
    n0 = estimate_point_normals(p, nb) * rng.choice([-1.0, 1.0], (len(p), 1))
    out = orient_normals(p, n0, nb[:, :10])
    ok = np.einsum("ij,ij->i", out, true_n) > 0
    assert ok[:3000].mean() > 0.99 and ok[3000:].mean() > 0.99


def test_orient_normals_rejects_bad_input():
    from o3dskin.geometry import orient_normals

    p = sphere_cloud(50, seed=1)
    nb = np.tile(np.arange(5), (50, 1))
    with pytest.raises(GeometryError, match="normals must have"):
        orient_normals(p, p[:10], nb)
    with pytest.raises(GeometryError, match="neighbours must be"):
        orient_normals(p, p, nb + 50)
    with pytest.raises(GeometryError, match="points must be"):
        orient_normals(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 2), int))


def test_ply_point_clouds_read_without_open3d_like_open3d(tmp_path):
    """read_ply_points (NumPy only) gives Open3D's arrays for binary point clouds — double or float coordinates,
    normals, 8-bit or float colours — and declines what it does not read (ASCII, meshes, list properties, 16-bit
    colours), which load_geometry then reads with Open3D."""
    import open3d as o3d

    from o3dskin.geometry import load_geometry, read_ply_points

    rng = np.random.default_rng(4)
    P, N, C = rng.random((500, 3)), rng.normal(size=(500, 3)), rng.random((500, 3))
    for normals in (False, True):
        for colors in (False, True):
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
            if normals:
                pc.normals = o3d.utility.Vector3dVector(N)
            if colors:
                pc.colors = o3d.utility.Vector3dVector(C)
            f = tmp_path / f"c{normals:d}{colors:d}.ply"
            o3d.io.write_point_cloud(str(f), pc)
            ref = o3d.io.read_point_cloud(str(f))
            pts, nrm, col = read_ply_points(f)
            assert np.array_equal(pts, np.asarray(ref.points))
            assert (nrm is None) != normals and (col is None) != colors
            if normals:
                assert np.array_equal(nrm, np.asarray(ref.normals))
            if colors:
                assert np.array_equal(col, np.asarray(ref.colors))
            sh = load_geometry(f)
            assert not sh.is_mesh and np.array_equal(sh.points, pts)
            o3d.io.write_point_cloud(str(tmp_path / "a.ply"), pc, write_ascii=True)
            assert read_ply_points(tmp_path / "a.ply") is None
            assert load_geometry(tmp_path / "a.ply", without_open3d=True) is None
            assert np.array_equal(load_geometry(f, without_open3d=True).points, pts)
            ref_a = o3d.io.read_point_cloud(str(tmp_path / "a.ply"))
            assert np.array_equal(load_geometry(tmp_path / "a.ply").points, np.asarray(ref_a.points))

    def write(name, header, body):
        (tmp_path / name).write_bytes(("ply\nformat binary_little_endian 1.0\n" + header + "end_header\n").encode()
                                      + body)
        return tmp_path / name

    f32 = np.array([[0.5, 1.5, 2.5], [3.0, 4.0, 5.0]], "<f4")
    f = write("f32.ply", "element vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
              "element face 0\nproperty list uchar int vertex_indices\n", f32.tobytes())
    assert np.array_equal(read_ply_points(f)[0], f32.astype(np.float64))
    assert np.array_equal(read_ply_points(f)[0], np.asarray(o3d.io.read_point_cloud(str(f)).points))
    f = write("mesh.ply", "element vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
              "element face 1\nproperty list uchar int vertex_indices\n", f32.tobytes() + b"\x03" + b"\0" * 12)
    assert read_ply_points(f) is None
    rgb16 = np.zeros(2, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "<u2"), ("green", "<u2"), ("blue", "<u2")])
    f = write("c16.ply", "element vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
              "property ushort red\nproperty ushort green\nproperty ushort blue\n", rgb16.tobytes())
    assert read_ply_points(f) is None
    f = write("short.ply", "element vertex 5\nproperty float x\nproperty float y\nproperty float z\n", f32.tobytes())
    assert read_ply_points(f) is None  # (truncated: fewer points than announced)


def test_rig_accepts_the_target_already_cleaned(tpl):
    """rig(target, cleaned=clean(target)) is rig(target); a cleaned Shape of another target is refused."""
    from o3dskin.geometry import as_shape, clean
    from o3dskin.rig import rig
    from o3dskin.synth import Generator

    c = Generator(0).case(0, kind="cloud", n_points=2500, noise=0.0, holes=0)
    raw = as_shape(c.points)
    a = rig(raw, tpl, hand_search=False)
    b = rig(raw, tpl, hand_search=False, cleaned=clean(raw))
    for k in ("weights", "joints", "rest_points", "pose", "trans", "template_points", "confidence"):
        x, y = getattr(a, k), getattr(b, k)
        x, y = (x.toarray(), y.toarray()) if hasattr(x, "toarray") else (x, y)
        assert np.array_equal(x, y), k
    with pytest.raises(ValueError, match="cleaned"):
        rig(raw, tpl, cleaned=clean(as_shape(c.points[:1000])).points)
    with pytest.raises(ValueError, match="cleaned"):
        rig(as_shape(c.points[:1000]), tpl, cleaned=clean(raw))


def test_midpoint_subdivision_keeps_the_points_and_the_orientation():
    """Each triangle in four: the input points first and unmoved, one new point per edge (its midpoint), the
    surface, its area and its orientation unchanged; bad input named."""
    from o3dskin.geometry import GeometryError, face_normals, midpoint_subdivision

    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])  # a tetrahedron, outward
    V2, F2 = midpoint_subdivision(V, F)
    assert len(V2) == 4 + 6 and len(F2) == 16
    np.testing.assert_array_equal(V2[:4], V)
    mids = {tuple(np.round(0.5 * (V[i] + V[j]), 9)) for i in range(4) for j in range(i + 1, 4)}
    assert {tuple(np.round(p, 9)) for p in V2[4:]} == mids

    def area(P, T):
        return 0.5 * np.linalg.norm(face_normals(P, T, normalize=False), axis=1).sum()

    np.testing.assert_allclose(area(V2, F2), area(V, F))
    # every small triangle faces the way of the triangle it came from
    n0 = face_normals(V, F)
    n2 = face_normals(V2, F2).reshape(4, len(F), 3)
    assert np.all(np.einsum("fd,kfd->kf", n0, n2) > 0.99)
    with pytest.raises(GeometryError, match="midpoint_subdivision"):
        midpoint_subdivision(V, F + 4)
