"""Real spherical-harmonic basis of the PDM angle coefficient: closed forms, scipy, orthonormality."""
import math

import numpy as np
import pytest
import scipy.special as sp
import torch

from pdmssd.models.model_utils.spherical_harmonics import (num_sh_coefficients, offset_directions,
                                                           real_sh_basis)


def _scipy_real_sh(l, m, theta, phi):
    """3DGS/Plenoxels real SH from scipy's complex (Condon-Shortley phased) harmonics."""
    y = sp.sph_harm_y(l, abs(m), theta, phi)
    if m < 0:
        return math.sqrt(2) * y.imag
    if m == 0:
        return y.real
    return math.sqrt(2) * y.real


@pytest.mark.parametrize('degree', [0, 1, 2, 3, 4])
def test_matches_scipy(degree):
    rng = np.random.default_rng(degree)
    v = rng.normal(size=(200, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    theta, phi = np.arccos(v[:, 2]), np.arctan2(v[:, 1], v[:, 0])
    basis = real_sh_basis(torch.tensor(v, dtype=torch.float64), degree).numpy()
    assert basis.shape == (200, (degree + 1) ** 2)
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            np.testing.assert_allclose(basis[:, l * l + l + m], _scipy_real_sh(l, m, theta, phi), atol=1e-12,
                                       err_msg=f'l={l} m={m}')


def test_closed_form_values():
    """Hand-derived values of the 3DGS constants at the axes."""
    e = torch.eye(3, dtype=torch.float64)               # +x, +y, +z
    b = real_sh_basis(e, 3)
    c0, c1 = 0.5 / math.sqrt(math.pi), math.sqrt(3 / (4 * math.pi))
    assert torch.allclose(b[:, 0], torch.full((3,), c0, dtype=torch.float64))
    # degree 1 is (-c1 y, c1 z, -c1 x)
    assert b[1, 1].item() == pytest.approx(-c1) and b[2, 2].item() == pytest.approx(c1)
    assert b[0, 3].item() == pytest.approx(-c1)
    # Y_2^0 = sqrt(5/16pi) (3z^2 - 1): +z -> 2 sqrt(5/16pi), +x -> -sqrt(5/16pi)
    assert b[2, 6].item() == pytest.approx(2 * math.sqrt(5 / (16 * math.pi)))
    assert b[0, 6].item() == pytest.approx(-math.sqrt(5 / (16 * math.pi)))
    # Y_3^0 = sqrt(7/16pi) (5z^3 - 3z) -> 2 sqrt(7/16pi) at +z ; Y_3^3 = -sqrt(35/32pi) x (x^2-3y^2) at +x
    assert b[2, 12].item() == pytest.approx(2 * math.sqrt(7 / (16 * math.pi)))
    assert b[0, 15].item() == pytest.approx(-math.sqrt(35 / (32 * math.pi)))
    b4 = real_sh_basis(e, 4)
    # Y_4^0 = 3/16 sqrt(1/pi) (35 z^4 - 30 z^2 + 3) -> 8 * 3/16 / sqrt(pi) at +z, 9/16/sqrt(pi) at +x
    assert b4[2, 20].item() == pytest.approx(1.5 / math.sqrt(math.pi))
    assert b4[0, 20].item() == pytest.approx(9 / 16 / math.sqrt(math.pi))


def test_orthonormal_on_sphere():
    """Gram matrix by Gauss-Legendre (cos theta) x uniform (phi) quadrature, exact for these polynomials."""
    n_t, n_p = 24, 48
    x, w = np.polynomial.legendre.leggauss(n_t)
    phi = np.arange(n_p) * 2 * np.pi / n_p
    ct, ph = np.meshgrid(x, phi, indexing='ij')
    st = np.sqrt(1 - ct ** 2)
    dirs = np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1).reshape(-1, 3)
    weights = (w[:, None] * np.full(n_p, 2 * np.pi / n_p)[None]).reshape(-1)
    for degree in range(5):
        y = real_sh_basis(torch.tensor(dirs), degree).numpy()
        gram = (y * weights[:, None]).T @ y
        np.testing.assert_allclose(gram, np.eye((degree + 1) ** 2), atol=1e-10, err_msg=f'degree {degree}')


def test_counts_and_errors():
    assert [num_sh_coefficients(d) for d in (0, 1, 2, 3, 4)] == [1, 4, 9, 16, 25]
    with pytest.raises(ValueError, match='SH degree'):
        num_sh_coefficients(5)
    with pytest.raises(ValueError, match='last dimension of 3'):
        real_sh_basis(torch.zeros(4, 2), 3)


def test_offset_directions_convention():
    off = torch.tensor([[0.0, 0.0], [0.8, 0.0], [-0.4, 0.4], [0.0, -1.2]])
    d = offset_directions(off)
    expect = torch.tensor([[0, 0, 1], [1, 0, 0], [-1 / math.sqrt(2), 1 / math.sqrt(2), 0], [0, -1, 0]])
    assert torch.allclose(d, expect.float(), atol=1e-6)
    # in the z = 0 plane the terms odd in z vanish (e.g. Y_1^0, Y_2^{+-1}), except at the zero offset
    b = real_sh_basis(d, 3)
    assert torch.all(b[1:, [2, 5, 7]].abs() < 1e-7) and b[0, 2] > 0
