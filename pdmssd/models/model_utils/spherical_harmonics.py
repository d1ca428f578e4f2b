"""Real spherical-harmonic (SH) basis up to degree 4, as used by Plenoxels / 3D Gaussian splatting.

PDM-SSD's angle coefficient (paper Eq. 12) is alpha(d) = sum_{l,m} k_l^m Y_l^m(d): a learned SH expansion
evaluated at the unit direction d from a dilation centre to a filled cell.

Convention (the one of 3DGS and Plenoxels/svox2): index ``i = l*l + l + m`` for m = -l..l, and
Y_lm = sqrt(2) Im(Y_l^|m|) (m < 0), Y_l^0 (m = 0), sqrt(2) Re(Y_l^m) (m > 0), where Y_l^m is the complex
harmonic *with* the Condon-Shortley phase (scipy's ``sph_harm_y``) and the polar angle is measured from +z.
The basis is orthonormal on the unit sphere. The polynomials below are written in (x, y, z) of a unit vector.
"""
import math

import torch

MAX_SH_DEGREE = 4

# Normalisation constants: sqrt((2l+1)/(4 pi) * (l-|m|)!/(l+|m|)!) times the Legendre polynomial's factor.
SH_C0 = 0.5 / math.sqrt(math.pi)                                     # 0.28209479177387814
SH_C1 = math.sqrt(3.0 / (4.0 * math.pi))                              # 0.4886025119029199
SH_C2 = (0.5 * math.sqrt(15.0 / math.pi), -0.5 * math.sqrt(15.0 / math.pi), 0.25 * math.sqrt(5.0 / math.pi),
         -0.5 * math.sqrt(15.0 / math.pi), 0.25 * math.sqrt(15.0 / math.pi))
SH_C3 = (-0.25 * math.sqrt(35.0 / (2 * math.pi)), 0.5 * math.sqrt(105.0 / math.pi),
         -0.25 * math.sqrt(21.0 / (2 * math.pi)), 0.25 * math.sqrt(7.0 / math.pi),
         -0.25 * math.sqrt(21.0 / (2 * math.pi)), 0.25 * math.sqrt(105.0 / math.pi),
         -0.25 * math.sqrt(35.0 / (2 * math.pi)))
SH_C4 = (0.75 * math.sqrt(35.0 / math.pi), -0.75 * math.sqrt(35.0 / (2 * math.pi)),
         0.75 * math.sqrt(5.0 / math.pi), -0.75 * math.sqrt(5.0 / (2 * math.pi)),
         3.0 / 16.0 * math.sqrt(1.0 / math.pi), -0.75 * math.sqrt(5.0 / (2 * math.pi)),
         0.375 * math.sqrt(5.0 / math.pi), -0.75 * math.sqrt(35.0 / (2 * math.pi)),
         3.0 / 16.0 * math.sqrt(35.0 / math.pi))


def num_sh_coefficients(degree):
    """Number of basis functions of degree <= ``degree``: (degree + 1)^2."""
    if not isinstance(degree, int) or not 0 <= degree <= MAX_SH_DEGREE:
        raise ValueError(f'SH degree must be an integer in [0, {MAX_SH_DEGREE}], got {degree!r}')
    return (degree + 1) ** 2


def real_sh_basis(dirs, degree):
    """Evaluate the real SH basis at unit directions.

    Args:
        dirs: (..., 3) unit vectors (x, y, z); not re-normalised (the caller decides what a zero offset means).
        degree: maximum degree L in [0, 4].
    Returns:
        (..., (L+1)^2) basis values, index l*l + l + m.
    """
    n = num_sh_coefficients(degree)
    if dirs.shape[-1] != 3:
        raise ValueError(f'real_sh_basis: dirs must have a last dimension of 3, got shape {tuple(dirs.shape)}')
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        out += [SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2.0 * zz - xx - yy), SH_C2[3] * xz,
                SH_C2[4] * (xx - yy)]
    if degree >= 3:
        out += [SH_C3[0] * y * (3.0 * xx - yy), SH_C3[1] * xy * z, SH_C3[2] * y * (4.0 * zz - xx - yy),
                SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy), SH_C3[4] * x * (4.0 * zz - xx - yy),
                SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3.0 * yy)]
    if degree >= 4:
        out += [SH_C4[0] * xy * (xx - yy), SH_C4[1] * yz * (3.0 * xx - yy), SH_C4[2] * xy * (7.0 * zz - 1.0),
                SH_C4[3] * yz * (7.0 * zz - 3.0), SH_C4[4] * (zz * (35.0 * zz - 30.0) + 3.0),
                SH_C4[5] * xz * (7.0 * zz - 3.0), SH_C4[6] * (xx - yy) * (7.0 * zz - 1.0),
                SH_C4[7] * xz * (xx - 3.0 * yy), SH_C4[8] * (xx * (xx - 3.0 * yy) - yy * (3.0 * xx - yy))]
    basis = torch.stack(out, dim=-1)
    assert basis.shape[-1] == n
    return basis


def offset_directions(offsets_xy):
    """Unit directions for BEV offsets, PDM convention: d = (dx, dy, 0)/|(dx, dy)|, and (0, 0, 1) for a zero offset.

    Args:
        offsets_xy: (..., 2) metric offsets from the dilation centre's cell centre to the filled cell's centre.
    Returns:
        (..., 3) unit vectors.
    """
    norm = offsets_xy.norm(dim=-1, keepdim=True)
    zero = norm == 0
    planar = torch.cat([offsets_xy / norm.clamp_min(1e-12), torch.zeros_like(norm)], dim=-1)
    up = torch.zeros_like(planar)
    up[..., 2] = 1.0
    return torch.where(zero, up, planar)
