"""Spectral bases, cache, descriptors and extremities."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from o3dskin.basis import (BASIS_VERSION, SpectralBasis, cached_basis, compute_basis, default_cache_dir,
                           geodesic_extremities, hks, wks)
from o3dskin.geometry import GeometryError, clean, farthest_point_sample


def icosphere(level: int = 4):
    m = o3d.geometry.TriangleMesh.create_icosahedron().subdivide_midpoint(level)
    v = np.asarray(m.vertices)
    return v / np.linalg.norm(v, axis=1, keepdims=True), np.asarray(m.triangles).astype(np.int64)


def ellipsoid_cloud(n: int, axes=(1.0, 0.62, 0.37), seed: int = 0):
    p = np.random.default_rng(seed).standard_normal((n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True) * np.asarray(axes)


def star(level: int = 4):
    """A closed star-like surface with 5 tips (long 'arms' along fixed directions)."""
    v, f = icosphere(level)
    dirs = np.array([[0, 1, 0], [0.85, 0.5, 0.0], [-0.85, 0.5, 0.0], [0.35, -0.94, 0.0], [-0.35, -0.94, 0.0]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    length = np.array([1.2, 1.8, 1.8, 2.2, 2.2])
    r = 1.0 + (length[None, :] * np.exp(-(1.0 - v @ dirs.T) / 0.03)).sum(1)
    return v * r[:, None], f, dirs * (1.0 + length)[:, None]


def groups(evals, rel=0.05):
    """Multiplicities of (near-)repeated eigenvalues."""
    out, cur = [], 1
    for a, b in zip(evals[:-1], evals[1:]):
        if b - a <= rel * max(b, 1e-9):
            cur += 1
        else:
            out.append(cur)
            cur = 1
    out.append(cur)
    return out


def test_sphere_multiplicities_and_orthonormality():
    v, f = icosphere(4)
    b = compute_basis(v, f, k=25, normalize_area=False)
    assert isinstance(b, SpectralBasis) and b.n_points == len(v) and b.k == 25
    assert groups(b.evals[:16]) == [1, 3, 5, 7]
    np.testing.assert_allclose(b.evals[[0, 1, 4, 9]], [0, 2, 6, 12], rtol=0.01, atol=1e-8)
    assert b.orthonormality_error() < 1e-10
    assert np.all(np.diff(b.evals) >= -1e-9)
    assert b.info["laplacian"] == "mesh" and b.stiffness is not None
    # first eigenvector is constant; project / reconstruct are the M-orthogonal projection
    assert np.ptp(b.evecs[:, 0]) < 1e-8
    f_lo = b.evecs[:, :9] @ np.arange(1, 10)
    np.testing.assert_allclose(b.reconstruct(b.project(f_lo)), f_lo, atol=1e-9)
    # area normalisation: eigenvalues scale by the area, mass sums to one
    bn = compute_basis(v, f, k=25)
    assert bn.mass.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(bn.evals[1:], b.evals[1:] * b.mass.sum(), rtol=1e-6)


def test_mesh_and_point_cloud_bases_agree():
    v, f = icosphere(4)
    bm = compute_basis(v, f, k=16)
    p = np.random.default_rng(1).standard_normal((40000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    # an evenly spread sample (as scanners and compute_basis's own subsampling give): within 3 %
    bp = compute_basis(p[farthest_point_sample(p, 4000)], k=16)
    assert bp.info["laplacian"] == "point_cloud"
    assert groups(bp.evals[:16], rel=0.08) == [1, 3, 5, 7]
    np.testing.assert_allclose(bp.evals[1:16], bm.evals[1:16], rtol=0.03)
    # i.i.d. random points: the point-cloud Laplacian is biased low by a few % (~5 % here)
    br = compute_basis(p[:4000], k=16)
    np.testing.assert_allclose(br.evals[1:16], bm.evals[1:16], rtol=0.07)


def test_coordinates_round_trip_exactly():
    p = ellipsoid_cloud(3000)
    b = compute_basis(p, k=20)
    X = p
    err_plain = np.abs(b.reconstruct(b.project(X)) - X).max()
    bc = b.with_coordinates()
    assert bc.k == 23 and bc.n_eigen == 20 and bc.n_coordinate_functions == 3
    assert err_plain > 1e-3
    np.testing.assert_allclose(bc.reconstruct(bc.project(X)), X, atol=1e-10)
    assert bc.orthonormality_error() < 1e-10
    assert np.all(bc.evals[20:] > bc.evals[19] * 0.5)  # residuals are high-frequency
    # eigen-part unchanged, descriptors ignore the extra columns
    np.testing.assert_array_equal(bc.evecs[:, :20], b.evecs)
    np.testing.assert_allclose(hks(bc), hks(b))
    # mesh version too
    v, f = icosphere(3)
    v = v * [1.0, 0.7, 0.4]
    bm = compute_basis(v, f, k=12).with_coordinates()
    np.testing.assert_allclose(bm.reconstruct(bm.project(v)), v, atol=1e-10)


def test_subsampled_basis_matches_full_on_low_frequencies():
    p = ellipsoid_cloud(20000)
    full = compute_basis(p, k=14, subsample=0)
    sub = compute_basis(p, k=14, subsample=4000)
    assert sub.sub is not None and sub.sub.n_points == 4000 and sub.n_points == 20000
    assert sub.interp.shape == (20000, 4000)
    assert sub.orthonormality_error() < 1e-8
    C = full.evecs.T @ (full.mass[:, None] * sub.evecs)
    overlap = np.abs(np.diag(C))
    assert np.all(overlap[:8] > 0.97), overlap
    # the first ~10 subsample functions live in the full low-frequency space
    assert np.all(np.linalg.norm(C[:, :10], axis=0) > 0.98)
    np.testing.assert_allclose(sub.evals[1:10], full.evals[1:10], rtol=0.1)
    # coordinates round trip exactly on the full resolution even for a subsampled basis
    bc = sub.with_coordinates()
    np.testing.assert_allclose(bc.reconstruct(bc.project(p)), p, atol=1e-10)


def test_subsampled_mesh_uses_decimation():
    v, f = icosphere(5)  # 10242 vertices
    v = v * [1.0, 0.62, 0.37]
    full = compute_basis(v, f, k=10, subsample=0)
    sub = compute_basis(v, f, k=10, subsample=3000)
    assert "decimation" in sub.info["subsample"]
    C = full.evecs.T @ (full.mass[:, None] * sub.evecs)
    assert np.all(np.abs(np.diag(C))[:6] > 0.97)


def test_basis_is_deterministic_and_signed():
    p = ellipsoid_cloud(2000)
    a = compute_basis(p, k=10)
    b = compute_basis(p.copy(), k=10)
    np.testing.assert_array_equal(a.evecs, b.evecs)
    third = (a.mass[:, None] * a.evecs ** 3).sum(0)
    assert np.all(third[1:] >= -1e-6 * (a.mass[:, None] * np.abs(a.evecs) ** 3).sum(0)[1:])


def test_basis_errors():
    with pytest.raises(GeometryError, match="k=50"):
        compute_basis(ellipsoid_cloud(40), k=50)
    p = ellipsoid_cloud(100)
    p[3] = np.nan
    with pytest.raises(GeometryError, match="NaN"):
        compute_basis(p, k=5)
    with pytest.raises(ValueError):
        compute_basis(ellipsoid_cloud(100), k=0)


def test_cache_hit_returns_identical_arrays(tmp_path, monkeypatch):
    p = ellipsoid_cloud(3000)
    a = cached_basis(p, k=12, cache_dir=tmp_path)
    b = cached_basis(p, k=12, cache_dir=tmp_path)
    assert a.info["cache"] == "miss" and b.info["cache"] == "hit"
    for x, y in [(a.evals, b.evals), (a.evecs, b.evecs), (a.mass, b.mass)]:
        assert np.array_equal(x, y)
    assert (a.stiffness != b.stiffness).nnz == 0
    files = list(tmp_path.iterdir())
    assert len(files) == 1 and files[0].name.startswith("basis-") and files[0].suffix == ".npz"
    # another k / option -> another entry; a moved point -> another key
    assert cached_basis(p, k=10, cache_dir=tmp_path).info["cache"] == "miss"
    assert cached_basis(p, k=12, cache_dir=tmp_path, n_neighbors=20).info["cache"] == "miss"
    q = p.copy()
    q[0, 0] += 1e-6
    assert cached_basis(q, k=12, cache_dir=tmp_path).info["cache"] == "miss"
    assert len(list(tmp_path.glob("basis-*.npz"))) == 4
    assert not list(tmp_path.glob(".basis-*"))  # no temp files left
    # subsampled bases are cached compactly and rebuilt bit-identically
    big = ellipsoid_cloud(9000)
    c = cached_basis(big, k=12, cache_dir=tmp_path, subsample=2000)
    d = cached_basis(big, k=12, cache_dir=tmp_path, subsample=2000)
    assert d.info["cache"] == "hit" and d.sub is not None
    assert np.array_equal(c.evecs, d.evecs) and np.array_equal(c.mass, d.mass)
    assert np.array_equal(c.sub.evecs, d.sub.evecs)
    # a corrupt cache file is recomputed
    path = d.info["cache_path"]
    with open(path, "wb") as fh:
        fh.write(b"garbage")
    e = cached_basis(big, k=12, cache_dir=tmp_path, subsample=2000)
    assert e.info["cache"] == "miss" and np.array_equal(e.evecs, c.evecs)
    # environment variable
    monkeypatch.setenv("O3DSKIN_CACHE", str(tmp_path / "env"))
    assert default_cache_dir() == tmp_path / "env"
    cached_basis(p, k=6)
    assert len(list((tmp_path / "env").glob("basis-*.npz"))) == 1
    monkeypatch.delenv("O3DSKIN_CACHE")
    assert default_cache_dir() == __import__("pathlib").Path.home() / ".cache" / "o3dskin"
    with pytest.raises(TypeError):
        cached_basis(p, k=6, cache_dir=tmp_path, bogus=1)
    assert BASIS_VERSION in d.info["version"]


def test_hks_wks():
    v, f = icosphere(3)
    b = compute_basis(v * [1.0, 0.7, 0.5], f, k=30)
    h = hks(b, n_times=16)
    w = wks(b, n_energies=64, variance=6)
    assert h.shape == (len(v), 16) and w.shape == (len(v), 64)
    assert np.all(np.isfinite(h)) and np.all(np.isfinite(w)) and np.all(h > 0) and np.all(w >= 0)
    # on a perfect sphere every point has the same signature
    bs = compute_basis(*icosphere(3), k=16)
    hs = hks(bs)
    assert np.ptp(hs, axis=0).max() < 1e-2 * np.abs(hs).max()  # (up to the 12 valence-5 vertices)
    # explicit times
    assert hks(b, times=[0.01, 0.1]).shape == (len(v), 2)


def test_extremities_of_a_star():
    v, f, tips = star(4)
    s = clean((v, f))
    idx, score = geodesic_extremities(s, k=5)
    assert len(idx) == 5 and np.all(np.diff(score) <= 1e-12) and score.max() <= 1.0
    found = s.points[idx]
    # each tip found exactly once
    d = np.linalg.norm(found[:, None, :] - tips[None, :, :], axis=2)
    assert sorted(np.argmin(d, axis=1).tolist()) == [0, 1, 2, 3, 4]
    assert np.all(d.min(1) < 0.25)
    # as a point cloud, too
    pc = s.to_open3d().sample_points_uniformly(15000)
    sp = clean(pc)
    idx2, _ = geodesic_extremities(sp, k=5)
    d2 = np.linalg.norm(sp.points[idx2][:, None, :] - tips[None, :, :], axis=2)
    assert sorted(np.argmin(d2, axis=1).tolist()) == [0, 1, 2, 3, 4]


def test_extremities_of_the_body_template():
    template = pytest.importorskip("o3dskin.template")
    T = template.load_template()
    s = clean((T.vertices, T.faces))
    idx, score = geodesic_extremities(s, k=5)
    P = s.points[idx]
    head = P[np.argmax(P[:, 1])]
    assert head[1] > 0.95 * s.points[:, 1].max()
    feet = P[P[:, 1] < 0.15]
    hands = P[(P[:, 1] > 0.5) & (P[:, 1] < 1.3)]
    assert len(feet) == 2 and len(hands) == 2
    assert np.sign(feet[:, 0]).sum() == 0 and np.sign(hands[:, 0]).sum() == 0  # one left, one right
    assert np.all(np.abs(hands[:, 0]) > 0.3)


def test_template_basis():
    template = pytest.importorskip("o3dskin.template")
    T = template.load_template()
    s = clean((T.vertices, T.faces))
    b = compute_basis(s, k=30)
    assert b.info["laplacian"] == "mesh" and b.orthonormality_error() < 1e-9
    assert b.evals[0] == 0.0 and b.evals[1] > 0


@pytest.mark.slow
@pytest.mark.parametrize("n", [60_000, 1_000_000])
def test_large_point_cloud_basis(n):
    p = ellipsoid_cloud(n, axes=(0.3, 0.9, 0.2), seed=3)
    b = compute_basis(p, k=120)
    assert b.evecs.shape == (n, 120) and b.sub.n_points == 12000
    assert b.orthonormality_error() < 1e-8


def test_disconnected_touching_mesh_gets_one_zero_mode():
    v1, f1 = icosphere(3)
    v2, f2 = icosphere(3)
    v2 = v2 * 0.8 + [1.5, 0.0, 0.0]  # overlapping second part (e.g. a separate head mesh)
    s = clean((np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)])))
    b = compute_basis(s, k=8)
    assert b.info["laplacian"] == "point_cloud" and "2 connected components" in b.info["note"]
    assert b.evals[0] == 0.0 and b.evals[1] > 1e-3 * b.evals[7]


def test_unclean_input_gets_a_clear_error():
    v, f = icosphere(3)
    v2 = np.vstack([v, [[5.0, 5.0, 5.0]]])  # an unreferenced vertex has no area
    with pytest.raises(GeometryError, match="run geometry.clean"):
        compute_basis(v2, f, k=6)
