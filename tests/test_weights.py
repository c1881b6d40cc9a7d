"""Skinning-weight transfer (issue 4): the five methods, validity, robustness, inpainting, input errors."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

from o3dskin.basis import compute_basis
from o3dskin.correspondence import Correspondence
from o3dskin.geometry import Shape, as_shape, clean

from _gt import gt_corr as _gt_corr
from o3dskin.weights import METHODS, WeightTransferError, inpaint_weights, transfer_weights, weight_errors

K = 30  # eigenfunctions: enough for the tests, fast


@pytest.fixture(scope="module")
def basis_T(tpl):
    return compute_basis(tpl.vertices, tpl.faces, k=K)


def gt_corr(case, shape, template) -> Correspondence:
    """The generator's true correspondence, in the cleaned target's point order."""
    return _gt_corr(case, shape, template, with_pose=True)


def assert_valid(W, n, B, max_k=None):
    assert sp.isspmatrix_csr(W) or isinstance(W, sp.csr_array)
    assert W.shape == (n, B)
    assert np.all(np.isfinite(W.data)) and W.data.min() >= 0
    np.testing.assert_allclose(np.asarray(W.sum(axis=1)).ravel(), 1.0, atol=1e-9)
    if max_k is not None:
        assert np.diff(W.indptr).max() <= max_k


@pytest.fixture(scope="module")
def rest_identity(tpl, basis_T):
    """The template itself as target (same points, same basis): C = identity."""
    shape = clean(as_shape(tpl.vertices, tpl.faces))
    assert shape.n_points == tpl.n_vertices and np.array_equal(shape.index_map, np.arange(tpl.n_vertices))
    n = tpl.n_vertices
    F = tpl.faces
    tri = np.full(n, -1)
    for k in range(3):
        tri[F[:, k]] = np.arange(len(F))
    bary = (F[tri] == np.arange(n)[:, None]).astype(float)
    corr = Correspondence(C=np.eye(K), p2p=np.arange(n), template_tri=tri, template_bary=bary,
                          confidence=np.ones(n), pose=np.zeros((tpl.skeleton.n_bones, 3)), trans=np.zeros(3),
                          template_points=tpl.vertices.copy())
    return shape, corr


def test_identity_map_rest(tpl, basis_T, rest_identity):
    shape, corr = rest_identity
    W_T = tpl.weights
    opts = dict(basis_template=basis_T, basis_target=basis_T)
    # C rebuilt from the identity point map in identical bases is the identity
    C = basis_T.project(basis_T.evecs[corr.p2p])
    np.testing.assert_allclose(C, np.eye(K), atol=1e-8)
    for m in ("p2p", "refined"):
        W = transfer_weights(tpl, shape, corr, m, **opts)
        assert abs(W - W_T).max() < 1e-12, m
    # functional: exactly the low-pass projection Phi Phi^T M W (what an identity map can reproduce with K
    # eigenfunctions); its error is the truncation error of the template's own weights, nothing more
    proj = basis_T.reconstruct(basis_T.project(W_T.toarray()))
    raw = transfer_weights(tpl, shape, corr, "functional-raw", raw=True, **opts)
    np.testing.assert_allclose(raw, proj, atol=1e-9)
    np.testing.assert_allclose(raw.sum(1), 1.0, atol=1e-9)  # constants map to constants
    Wf = transfer_weights(tpl, shape, corr, "functional", **opts)
    trunc = weight_errors(proj, W_T)["mse_mean"]
    err = weight_errors(Wf, W_T)["mse_mean"]
    assert err <= 1.1 * trunc + 1e-12  # clipping + renormalising does not add error beyond truncation
    # coordinate (eqs 7-10): nearest template vertex to the low-pass xyz
    Xs = basis_T.reconstruct(basis_T.project(tpl.vertices))
    from scipy.spatial import cKDTree

    nn = cKDTree(tpl.vertices).query(Xs)[1]
    Wc = transfer_weights(tpl, shape, corr, "coordinate", **opts)
    same = np.all(np.abs((Wc - W_T[nn]).toarray()) < 1e-9, axis=1)
    assert same.mean() > 0.999  # up to near-ties of the nearest-vertex search (C is the identity to 1e-10)
    assert weight_errors(Wc, W_T)["argmax_acc"] > 0.6  # low-pass xyz shrink extremities: the seed's weakness
    # refined without an embedding: coordinate-residual functions make the mapped xyz exact, hence the weights
    no_emb = dataclasses.replace(corr, template_tri=None, template_bary=None)
    Wr, info = transfer_weights(tpl, shape, no_emb, "refined", return_info=True, **opts)
    assert info["embedding"] == "coordinate-residual map"
    assert abs(Wr - W_T).max() < 1e-6


def test_identity_map_posed_same_topology(tpl, gen, basis_T):
    """Average body posed (the template's own shape, same triangulation), true correspondence."""
    c = gen.case(1, kind="same", style="action", shape={})
    shape = clean(as_shape(c.points, c.faces))
    corr = gt_corr(c, shape, tpl)
    W_gt = c.weights[shape.index_map]
    assert np.array_equal(corr.p2p, shape.index_map)
    for m in ("p2p", "refined"):
        W, info = transfer_weights(tpl, shape, corr, m, return_info=True)
        assert abs(W - W_gt).max() < 1e-9, m
        if m == "refined":
            assert info["rejected"] == 0
    bS = compute_basis(shape, k=K)
    for m in ("functional", "coordinate"):
        W = transfer_weights(tpl, shape, corr, m, basis_template=basis_T, basis_target=bS)
        e = weight_errors(W, W_gt)
        assert e["mse_mean"] < 0.01 and e["argmax_acc"] > 0.6, (m, e)


@pytest.fixture(scope="module")
def cloud_case(gen):
    c = gen.case(4, kind="cloud", style="contact", n_points=4000, noise=0.002, holes=2)
    return c, clean(as_shape(c.points))


@pytest.fixture(scope="module")
def mesh_case(gen):
    c = gen.case(5, kind="same", style="walk")
    return c, clean(as_shape(c.points, c.faces))


@pytest.mark.parametrize("which", ["mesh", "cloud"])
def test_valid_weights_every_method(tpl, basis_T, mesh_case, cloud_case, which):
    c, shape = mesh_case if which == "mesh" else cloud_case
    corr = gt_corr(c, shape, tpl)
    # a noisy map: 10% of the points sent to random template vertices (exercises rejection + inpainting)
    rng = np.random.default_rng(1)
    bad = rng.random(shape.n_points) < 0.1
    p2p = corr.p2p.copy()
    p2p[bad] = rng.integers(0, tpl.n_vertices, bad.sum())
    tri = corr.template_tri.copy()
    tri[bad] = rng.integers(0, len(tpl.faces), bad.sum())
    corr = dataclasses.replace(corr, p2p=p2p, template_tri=tri)
    bS = compute_basis(shape, k=K)
    B = tpl.skeleton.n_bones
    for m in METHODS:
        W = transfer_weights(tpl, shape, corr, m, basis_template=basis_T, basis_target=bS)
        assert_valid(W, shape.n_points, B)
        W4 = transfer_weights(tpl, shape, corr, m, basis_template=basis_T, basis_target=bS, max_influences=4)
        assert_valid(W4, shape.n_points, B, max_k=4)
    raw = transfer_weights(tpl, shape, corr, "functional-raw", raw=True, basis_template=basis_T, basis_target=bS)
    assert isinstance(raw, np.ndarray) and raw.shape == (shape.n_points, B) and raw.min() < 0  # raw: not clipped
    # the corrupted pairs are rejected and inpainted (or re-paired on the aligned registered template by default):
    # refined beats copying them
    W_gt = c.weights[shape.index_map]
    e_p2p = weight_errors(transfer_weights(tpl, shape, corr, "p2p"), W_gt)["mse_mean"]
    Wr, info = transfer_weights(tpl, shape, corr, "refined", reembed=0, return_info=True)
    assert info["accepted"][bad].mean() < 0.1
    assert weight_errors(Wr, W_gt)["mse_mean"] < 0.35 * e_p2p
    Wr, info = transfer_weights(tpl, shape, corr, "refined", return_info=True)
    assert info["repaired"] > 0.5 * bad.sum()
    assert weight_errors(Wr, W_gt)["mse_mean"] < 0.35 * e_p2p


def test_bases_computed_when_missing(tpl, cloud_case):
    c, shape = cloud_case
    corr = gt_corr(c, shape, tpl)
    W, info = transfer_weights(tpl, shape, corr, "coordinate", k=20, return_info=True)
    assert info["C_source"] == "p2p" and info["basis_target"] == "computed"
    assert_valid(W, shape.n_points, tpl.skeleton.n_bones)


def test_refined_at_least_as_accurate_as_coordinate(tpl, basis_T, cloud_case):
    c, shape = cloud_case
    corr = gt_corr(c, shape, tpl)
    W_gt = c.weights[shape.index_map]
    bS = compute_basis(shape, k=K)
    e_c = weight_errors(transfer_weights(tpl, shape, corr, "coordinate", basis_template=basis_T, basis_target=bS),
                        W_gt)
    e_r = weight_errors(transfer_weights(tpl, shape, corr, "refined"), W_gt)
    assert e_r["mse_mean"] <= e_c["mse_mean"] and e_r["mse_max"] <= e_c["mse_max"]
    assert e_r["mse_mean"] * 100 < 0.08  # the figure for noisy clouds with holes (this one is sparse)


def test_refined_without_embedding_uses_coordinate_residual_map(tpl, basis_T, cloud_case):
    """Only p2p + pose (no template_tri/bary): the surface point comes from the coordinate-residual map."""
    c, shape = cloud_case
    corr = dataclasses.replace(gt_corr(c, shape, tpl), template_tri=None, template_bary=None)
    W_gt = c.weights[shape.index_map]
    bS = compute_basis(shape, k=K)
    W, info = transfer_weights(tpl, shape, corr, "refined", basis_template=basis_T, basis_target=bS,
                               return_info=True)
    assert info["embedding"] == "coordinate-residual map"
    assert_valid(W, shape.n_points, tpl.skeleton.n_bones)
    e_c = weight_errors(transfer_weights(tpl, shape, corr, "coordinate", basis_template=basis_T, basis_target=bS),
                        W_gt)
    assert weight_errors(W, W_gt)["mse_mean"] <= e_c["mse_mean"]


def test_rest_pose_second_pass(tpl, cloud_case):
    c, shape = cloud_case
    corr = gt_corr(c, shape, tpl)
    W_gt = c.weights[shape.index_map]
    rest = c.rest_points[shape.index_map]
    for mode in ("replace", "fill"):
        W, info = transfer_weights(tpl, shape, corr, "refined", rest_points=rest, rest_mode=mode, return_info=True)
        assert_valid(W, shape.n_points, tpl.skeleton.n_bones)
        assert weight_errors(W, W_gt)["mse_mean"] * 100 < 0.08
        assert info["rest_pass_used"] > 0


@pytest.mark.slow
def test_refined_vs_coordinate_with_correspond(tpl, gen):
    from o3dskin.correspondence import correspond

    c = gen.case(2, kind="cloud", style="relaxed", n_points=8000, noise=0.002, holes=0)
    shape = clean(as_shape(c.points))
    corr = correspond(tpl, shape)
    W_gt = c.weights[shape.index_map]
    e_c = weight_errors(transfer_weights(tpl, shape, corr, "coordinate"), W_gt)
    e_r = weight_errors(transfer_weights(tpl, shape, corr, "refined"), W_gt)
    assert e_r["mse_mean"] <= e_c["mse_mean"]


def test_shared_triangulation_gives_the_template_weights(tpl, gen):
    """Another body in an action pose with the template's triangulation, through the automatic correspondence
    (mapped vertex for vertex): the refined default reproduces the weights, none rejected."""
    from o3dskin.correspondence import correspond

    c = gen.case(3, kind="same", style="action")
    shape = clean(as_shape(c.points, c.faces))
    corr = correspond(tpl, shape)
    W, info = transfer_weights(tpl, shape, corr, "refined", return_info=True)
    assert info["rejected"] == 0
    assert abs(W - c.weights[shape.index_map]).max() < 1e-9


def test_inpaint_partition_of_unity_and_constants():
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=30)
    V = np.asarray(m.vertices)
    F = np.asarray(m.triangles).astype(np.int64)
    n = len(V)
    rng = np.random.default_rng(0)
    W0 = np.zeros((n, 3))
    W0[:, 0] = (V[:, 2] + 1) / 2
    W0[:, 1] = 1 - W0[:, 0]
    known = V[:, 2] < 0.3
    W0[~known] = rng.random((np.sum(~known), 3))  # garbage where unknown
    W, info = inpaint_weights(V, F, W0, known)
    np.testing.assert_allclose(W[known], W0[known])
    np.testing.assert_allclose(W.sum(1), 1.0, atol=1e-8)  # constants are in Q's null space
    np.testing.assert_allclose(W[~known, 2], 0.0, atol=1e-12)  # a bone absent from the known rows stays 0
    # point-cloud version, both Laplacians
    for lap in ("robust", "knn"):
        Wc, _ = inpaint_weights(V, None, W0, known, cloud_laplacian=lap)
        np.testing.assert_allclose(Wc.sum(1), 1.0, atol=1e-8)
        assert np.all(Wc[~known, 0] > -0.05) and np.all(Wc[~known, 0] < 1.05)


@pytest.mark.parametrize("lap_w,max_bi", [(0.0, 15000), (0.1, 15000), (0.1, 0)])
def test_inpaint_solves_the_squared_laplacian_system(lap_w, max_bi):
    """The filled rows minimise tr(W^T Q W) with the known rows fixed: Q = L M^-1 L (+ w L), or Q = L for the
    harmonic fill of very large holes — checked against the whole system assembled and solved densely."""
    import open3d as o3d

    from o3dskin.weights import _laplacian

    m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=12)
    V = np.asarray(m.vertices)
    F = np.asarray(m.triangles).astype(np.int64)
    rng = np.random.default_rng(1)
    W0 = rng.random((len(V), 4))
    W0 /= W0.sum(1, keepdims=True)
    known = V[:, 0] < 0.2
    W, info = inpaint_weights(V, F, W0, known, laplacian_weight=lap_w, full_fraction=0.0, max_biharmonic=max_bi)
    assert info.get("harmonic", False) == (max_bi == 0)
    L, mass = _laplacian(V, F)
    L = L.toarray()
    Q = L if max_bi == 0 else L @ np.diag(1.0 / mass) @ L
    Q = Q + lap_w * L
    u = ~known
    X = np.linalg.solve(Q[np.ix_(u, u)], -Q[np.ix_(u, known)] @ W0[known])
    np.testing.assert_allclose(W[u], X, atol=1e-9)
    np.testing.assert_array_equal(W[known], W0[known])


def test_errors(tpl, cloud_case):
    c, shape = cloud_case
    corr = gt_corr(c, shape, tpl)
    with pytest.raises(WeightTransferError, match="unknown weight-transfer method"):
        transfer_weights(tpl, shape, corr, "nearest")
    with pytest.raises(ValueError, match="unknown option"):
        transfer_weights(tpl, shape, corr, "p2p", bogus=1)
    with pytest.raises(ValueError, match="corr.p2p"):
        transfer_weights(tpl, shape, dataclasses.replace(corr, p2p=corr.p2p[:-1]), "p2p")
    with pytest.raises(ValueError, match="corr.p2p"):
        transfer_weights(tpl, shape, dataclasses.replace(corr, p2p=corr.p2p + tpl.n_vertices), "p2p")
    with pytest.raises(ValueError, match="template_tri"):
        transfer_weights(tpl, shape, dataclasses.replace(corr, template_tri=corr.template_tri[:5]), "refined")
    with pytest.raises(ValueError, match="max_influences"):
        transfer_weights(tpl, shape, corr, "p2p", max_influences=0)
    with pytest.raises(ValueError, match="rest_points"):
        transfer_weights(tpl, shape, corr, "refined", rest_points=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="accept_angle"):
        transfer_weights(tpl, shape, corr, "refined", accept_angle=0)
    bad_pts = shape.points.copy()
    bad_pts[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        transfer_weights(tpl, Shape(bad_pts), corr, "p2p")
    with pytest.raises(ValueError, match="Shape"):
        transfer_weights(tpl, shape.points, corr, "p2p")
    # template weights that no longer match the template (rows != vertices, NaN)
    t2 = dataclasses.replace(tpl)
    t2.weights = tpl.weights[:-1]
    with pytest.raises(ValueError, match="rows but the template has"):
        transfer_weights(t2, shape, corr, "p2p")
    t3 = dataclasses.replace(tpl)
    W = tpl.weights.copy()
    W.data[0] = np.nan
    t3.weights = W
    with pytest.raises(ValueError, match="NaN"):
        transfer_weights(t3, shape, corr, "p2p")
