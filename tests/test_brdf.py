"""BRDF terms against analytic truths (normalisation, closed-form albedos, sampling pdfs)."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import view_hemisphere_grid
from probetool import brdf


def _hemisphere_integral(f, n=2000):
    """∫ f(cos θ) dω over the upper hemisphere by the midpoint rule in θ (tolerance ~1e-6)."""
    theta = (np.arange(n) + 0.5) / n * (np.pi / 2)
    return 2 * np.pi * np.sum(f(np.cos(theta)) * np.sin(theta)) * (np.pi / 2 / n)


@pytest.mark.parametrize("alpha", [0.05, 0.2, 0.5, 1.0])
def test_ggx_d_is_normalised(alpha):
    assert _hemisphere_integral(lambda c: brdf.ggx_d(c, alpha) * c, 20000) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("alpha", [0.1, 0.5, 1.0])
def test_charlie_d_is_normalised(alpha):
    assert _hemisphere_integral(lambda c: brdf.charlie_d(c, alpha) * c) == pytest.approx(1.0, abs=1e-4)


def test_visibility_closed_form_at_alpha_one():
    # α = 1: V = 0.5/(n·l + n·v), D = 1/π, so E_ss(n·v) = ∫₀¹ μ/(μ + n·v) dμ = 1 − n·v ln(1 + 1/n·v).
    for nv in [0.1, 0.5, 0.9]:
        e = brdf.dfg(nv, 1.0, 4096).sum()
        assert e == pytest.approx(1.0 - nv * np.log1p(1.0 / nv), abs=2e-5)


def test_dfg_mirror_limit_and_range():
    ab = brdf.dfg(np.array([0.05, 0.5, 1.0]), 0.0)
    # r = 0: A = 1 − (1 − n·v)⁵, B = (1 − n·v)⁵ (Schlick at the mirror direction).
    fc = (1 - np.array([0.05, 0.5, 1.0])) ** 5
    np.testing.assert_allclose(ab[:, 0], 1 - fc, atol=1e-4)
    np.testing.assert_allclose(ab[:, 1], fc, atol=1e-4)
    grid = brdf.dfg(np.linspace(0.01, 1, 9)[None], np.linspace(0, 1, 9)[:, None], 256)
    assert np.all(grid >= 0) and np.all(grid.sum(-1) <= 1 + 1e-6)


def test_dfg_matches_brute_force_in_l_space():
    # Independent check: midpoint rule over l on the hemisphere (no importance sampling).
    nv, r = 0.3, 0.6
    a = r * r
    l, v, h, nl, dw = view_hemisphere_grid(1500, nv)
    f = brdf.ggx_d(h[..., 2], a) * brdf.smith_visibility_height_correlated(nv, nl, a) * nl * dw
    fc = (1 - h @ v) ** 5
    expected = [(f * (1 - fc)).sum(), (f * fc).sum()]
    np.testing.assert_allclose(brdf.dfg(nv, r), expected, atol=2e-4)


def test_sampling_pdf_matches_histogram():
    alpha = 0.3
    u = brdf.hammersley(20000)
    h = brdf.sample_ggx_half_vector(u[:, 0], u[:, 1], alpha)
    np.testing.assert_allclose(np.linalg.norm(h, axis=-1), 1, atol=1e-12)
    # Fraction of samples with n·h > c equals ∫_{n·h>c} D (n·h) dω.
    for c in [0.9, 0.95, 0.99]:
        frac = np.mean(h[:, 2] > c)
        n = 20000
        th = (np.arange(n) + 0.5) / n * np.arccos(c)
        expected = 2 * np.pi * np.sum(brdf.ggx_d(np.cos(th), alpha) * np.cos(th) * np.sin(th)) * np.arccos(c) / n
        assert frac == pytest.approx(expected, abs=2e-3)
    # pdf of the reflected direction at n = v: D(n·h)(n·h)/(4 v·h) = D/4.
    assert brdf.ggx_pdf_reflected(0.9, 0.9, alpha) == pytest.approx(brdf.ggx_d(0.9, alpha) / 4)


def test_hammersley_is_deterministic_and_stratified():
    a, b = brdf.hammersley(64), brdf.hammersley(64)
    np.testing.assert_array_equal(a, b)
    assert np.all((a >= 0) & (a < 1))
    assert sorted(np.floor(a[:, 1] * 64).astype(int)) == list(range(64))


@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))
@settings(max_examples=200, deadline=None)
def test_tangent_frame_is_orthonormal(x, y, z):
    v = np.array([x, y, z])
    if np.linalg.norm(v) < 1e-3:
        return
    n = v / np.linalg.norm(v)
    t, b = brdf.tangent_frame(n)
    m = np.stack([t, b, n])
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(np.cross(t, b), n, atol=1e-9)
    np.testing.assert_allclose(brdf.local_to_world([0, 0, 1], n), n, atol=1e-12)


@given(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1))
@settings(max_examples=200, deadline=None)
def test_terms_are_finite_and_non_negative(c1, c2, r):
    a = brdf.alpha_from_roughness(r)
    for value in [brdf.ggx_d(c1, a), brdf.smith_visibility_height_correlated(c1, c2, a),
                  brdf.charlie_d(c1, a), brdf.charlie_visibility(c1, c2, a), brdf.neubelt_visibility(c1, c2),
                  brdf.fresnel_schlick(c1, 0.04)]:
        assert np.isfinite(value) and value >= 0


def test_roughness_level_mapping_round_trips():
    levels = 9
    r = brdf.roughness_for_level(np.arange(levels), levels)
    np.testing.assert_allclose(r, np.arange(levels) / 8)
    np.testing.assert_allclose(brdf.level_for_roughness(r, levels), np.arange(levels))
    assert brdf.roughness_for_level(0, 1) == 0
    with pytest.raises(ValueError):
        brdf.roughness_for_level(0, 0)


def test_cosine_directions_are_unit_cosine_distributed_and_follow_the_normal():
    # Malley's method: unit directions in n's hemisphere with cos θ = d·n = √(1 − ξ₀); under the pdf
    # cos θ/π, E[cos θ] = 2/3 and E[cos² θ] = 1/2 (a 64² midpoint grid of ξ: exact to ~1e-4).
    g = (np.arange(64) + 0.5) / 64
    xi = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(1, -1, 2)
    n = np.array([[0.3, -0.5, 0.81]])
    n /= np.linalg.norm(n)
    dirs, cos_t = brdf.cosine_directions(xi, n[:, None, :])
    assert dirs.shape == (1, 64 * 64, 3) and cos_t.shape == (1, 64 * 64)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(dirs @ n[0], cos_t, atol=1e-12)
    np.testing.assert_allclose(cos_t, np.sqrt(1.0 - xi[..., 0]), atol=0)
    assert cos_t.mean() == pytest.approx(2.0 / 3.0, abs=2e-4) and (cos_t ** 2).mean() == pytest.approx(0.5, abs=2e-4)
    local, _ = brdf.cosine_directions(np.array([[0.25, 0.125]]), np.array([[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(local, [[0.5 * np.cos(np.pi / 4), 0.5 * np.sin(np.pi / 4), np.sqrt(0.75)]], atol=1e-15)
