"""Ray casting kernels (numba) for the synthetic LiDAR: rays from the sensor origin against
analytic primitives and a bumpy ground plane; the nearest hit wins.

Primitive encoding (all arrays indexed by primitive p, P primitives in total):

=========  ==========  ===================================================================
array      shape       meaning
=========  ==========  ===================================================================
ptype      (P,) i4     0 oriented box, 1 finite cylinder (local z = axis), 2 ellipsoid
center     (P,3) f8    centre in the LiDAR frame
rot        (P,3,3) f8  local -> LiDAR rotation (columns = local axes)
half       (P,3) f8    box: half extents; cylinder: (r, r, half length); ellipsoid: semi-axes
group      (P,) i4     scene-object id (0..G-1); primitives of one object must be contiguous
=========  ==========  ===================================================================

Every primitive is tested only against the rays inside its angular bounding window
(columns ``col0..col0+ncol-1`` modulo C, beams ``beam0..beam1``), computed from its bounding
sphere, so the cost grows with the angular area objects cover, not with rays x primitives.
"""
import math

import numpy as np
from numba import njit

BOX, CYLINDER, ELLIPSOID = 0, 1, 2
_EPS = 1e-12


@njit(cache=True, fastmath=False)
def _intersect_local(ptype, o, d, h):
    """Nearest positive hit of ray o + t d (local frame, |d| arbitrary) with a primitive.

    Returns (t, nx, ny, nz) with the outward local normal, t = inf for a miss. A ray starting
    inside the primitive is treated as a miss (the sensor is never inside an object).
    """
    inf = np.inf
    if ptype == 0:  # slab test
        tn = -inf
        tf = inf
        axis = -1
        sign = 0.0
        for k in range(3):
            if abs(d[k]) < _EPS:
                if o[k] < -h[k] or o[k] > h[k]:
                    return inf, 0.0, 0.0, 0.0
                continue
            t1 = (-h[k] - o[k]) / d[k]
            t2 = (h[k] - o[k]) / d[k]
            s = -1.0
            if t1 > t2:
                t1, t2 = t2, t1
                s = 1.0
            if t1 > tn:
                tn = t1
                axis = k
                sign = s
            if t2 < tf:
                tf = t2
            if tn > tf:
                return inf, 0.0, 0.0, 0.0
        if tn <= 0.0 or axis < 0:
            return inf, 0.0, 0.0, 0.0
        n = [0.0, 0.0, 0.0]
        n[axis] = sign
        return tn, n[0], n[1], n[2]
    if ptype == 1:  # finite cylinder along local z: side surface and the two caps
        r = h[0]
        hz = h[2]
        best = inf
        nx = 0.0
        ny = 0.0
        nz = 0.0
        a = d[0] * d[0] + d[1] * d[1]
        if a > _EPS:
            b = o[0] * d[0] + o[1] * d[1]
            c = o[0] * o[0] + o[1] * o[1] - r * r
            disc = b * b - a * c
            if disc >= 0.0:
                t = (-b - math.sqrt(disc)) / a
                if t > 0.0:
                    z = o[2] + t * d[2]
                    if -hz <= z <= hz:
                        best = t
                        nx = (o[0] + t * d[0]) / r
                        ny = (o[1] + t * d[1]) / r
                        nz = 0.0
        if abs(d[2]) > _EPS:
            for s in (-1.0, 1.0):
                t = (s * hz - o[2]) / d[2]
                if 0.0 < t < best:
                    x = o[0] + t * d[0]
                    y = o[1] + t * d[1]
                    if x * x + y * y <= r * r:
                        best = t
                        nx = 0.0
                        ny = 0.0
                        nz = s
        return best, nx, ny, nz
    # ellipsoid: scale to the unit sphere (t is preserved by the per-axis scaling)
    ox = o[0] / h[0]
    oy = o[1] / h[1]
    oz = o[2] / h[2]
    dx = d[0] / h[0]
    dy = d[1] / h[1]
    dz = d[2] / h[2]
    a = dx * dx + dy * dy + dz * dz
    b = ox * dx + oy * dy + oz * dz
    c = ox * ox + oy * oy + oz * oz - 1.0
    if c <= 0.0:
        return inf, 0.0, 0.0, 0.0
    disc = b * b - a * c
    if disc < 0.0:
        return inf, 0.0, 0.0, 0.0
    t = (-b - math.sqrt(disc)) / a
    if t <= 0.0:
        return inf, 0.0, 0.0, 0.0
    # gradient of x^2/a^2 + ... at the hit
    nx = (ox + t * dx) / h[0]
    ny = (oy + t * dy) / h[1]
    nz = (oz + t * dz) / h[2]
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    return t, nx / nn, ny / nn, nz / nn


@njit(cache=True)
def cast_primitives(dirs, ptype, center, rot, half, group, col0, ncol, beam0, beam1,
                    max_range, num_groups):
    """Cast all rays against all primitives (each inside its angular window).

    Args:
        dirs: (B, C, 3) f8 unit ray directions (B beams, C azimuth columns).
        ptype, center, rot, half, group: primitive arrays (module docstring).
        col0, ncol: (P,) i8 first column and number of columns (wrapping modulo C).
        beam0, beam1: (P,) i8 inclusive beam range.
        max_range: hits farther than this are ignored.
        num_groups: G.
    Returns:
        depth (B,C) f8 (inf = no hit), prim (B,C) i4 (-1 = none), normal (B,C,3) f8 (LiDAR frame),
        alone (G,) i8: rays that hit group g when g is cast alone (occluders ignored).
    """
    B, C = dirs.shape[0], dirs.shape[1]
    depth = np.full((B, C), np.inf)
    prim = np.full((B, C), -1, dtype=np.int32)
    normal = np.zeros((B, C, 3))
    stamp = np.full((B, C), -1, dtype=np.int32)
    alone = np.zeros(num_groups, dtype=np.int64)
    o = np.zeros(3)
    d = np.zeros(3)
    P = ptype.shape[0]
    for p in range(P):
        R = rot[p]
        cx, cy, cz = center[p, 0], center[p, 1], center[p, 2]
        # sensor origin in the local frame: R^T (0 - c)
        for k in range(3):
            o[k] = -(R[0, k] * cx + R[1, k] * cy + R[2, k] * cz)
        g = group[p]
        for j in range(ncol[p]):
            c = (col0[p] + j) % C
            for b in range(beam0[p], beam1[p] + 1):
                wx, wy, wz = dirs[b, c, 0], dirs[b, c, 1], dirs[b, c, 2]
                for k in range(3):
                    d[k] = R[0, k] * wx + R[1, k] * wy + R[2, k] * wz
                t, lx, ly, lz = _intersect_local(ptype[p], o, d, half[p])
                if t > max_range:
                    continue
                if stamp[b, c] != g:
                    stamp[b, c] = g
                    alone[g] += 1
                if t < depth[b, c]:
                    depth[b, c] = t
                    prim[b, c] = p
                    for k in range(3):
                        normal[b, c, k] = R[k, 0] * lx + R[k, 1] * ly + R[k, 2] * lz
    return depth, prim, normal, alone


@njit(cache=True)
def _ground_t(dx, dy, den, c, off, bump_k, bump_phase, bump_amp):
    """Ray parameter t where the ray meets ``z = plane + bumps`` (``den`` = dz - a dx - b dy < 0, ``c`` the
    plane's offset), the bump offset there and its gradient (gx, gy): fixed-point iteration on the bump offset
    from the guess ``off`` (the bumps are centimetres, so it converges; a neighbouring ray's offset is a good
    guess), stopped once t moves less than 1 mm (the range noise is 2 cm), at most 4 steps."""
    t = (c + off) / den
    for _ in range(4):
        x = t * dx
        y = t * dy
        off = 0.0
        for k in range(bump_amp.shape[0]):
            off += bump_amp[k] * math.sin(bump_k[k, 0] * x + bump_k[k, 1] * y + bump_phase[k])
        t_new = (c + off) / den
        done = abs(t_new - t) < 1e-3
        t = t_new
        if done:
            break
    gx = 0.0
    gy = 0.0
    x = t * dx
    y = t * dy
    for k in range(bump_amp.shape[0]):
        cs = bump_amp[k] * math.cos(bump_k[k, 0] * x + bump_k[k, 1] * y + bump_phase[k])
        gx += cs * bump_k[k, 0]
        gy += cs * bump_k[k, 1]
    return t, off, gx, gy


@njit(cache=True)
def cast_ground(dirs, plane, bump_k, bump_phase, bump_amp, road, max_range, depth, prim, normal):
    """Intersect every ray with the ground, in place.

    The road is ``z = plane . (x, y, 1) + bumps(x, y)``: a plane with gentle slope plus a sum of low-amplitude
    sinusoids ``sum_i amp_i sin(k_i . (x, y) + phase_i)``. With ``road = (cos yaw, sin yaw, ego_u, road_half,
    curb_h)`` and ``curb_h > 0``, everything at ``|u| > road_half`` (u: the lateral road coordinate
    ``-x sin + y cos + ego_u``) is raised by ``curb_h`` (sidewalks and terrain behind a kerb), and the kerb's
    vertical face is hit where a ray crosses ``|u| = road_half`` below its top. A ground hit replaces the current
    hit when it is nearer; it is marked prim = -2.

    Args:
        dirs: (B, C, 3) unit directions; plane: (3,) (a, b, c) with z = a x + b y + c.
        bump_k: (K, 2) wave vectors; bump_phase, bump_amp: (K,).
        road: (5,) the kerb line above (curb_h = 0: no kerb; the sensor must be on the road, |ego_u| < road_half).
        depth, prim, normal: outputs of :func:`cast_primitives` (modified in place).
    """
    B, C = dirs.shape[0], dirs.shape[1]
    a, b, c = plane[0], plane[1], plane[2]
    curb = road[4] > 0.0 and abs(road[2]) < road[3]
    # the ground lies below z = plane + lift everywhere: a ray meets it no nearer than (c + lift) / den
    lift = np.abs(bump_amp).sum() + (road[4] if curb else 0.0) + 1e-6
    for i in range(B):
        guess = 0.0        # bump offset of the previous ray of this beam
        for j in range(C):
            dx, dy, dz = dirs[i, j, 0], dirs[i, j, 1], dirs[i, j, 2]
            den = dz - a * dx - b * dy
            if den >= -1e-9:  # ray parallel to or rising above the plane
                continue
            t_min = (c + lift) / den
            if t_min > max_range or t_min >= depth[i, j]:   # out of range, or behind a nearer hit
                continue
            t, off, gx, gy = _ground_t(dx, dy, den, c, guess, bump_k, bump_phase, bump_amp)
            guess = off
            nlx = 0.0
            nly = 0.0
            face = False
            if curb:
                du = -dx * road[1] + dy * road[0]        # d(lateral u)/dt
                if abs(du) > 1e-12:
                    edge = road[3] if du > 0 else -road[3]
                    tc = (edge - road[2]) / du            # where the ray crosses the kerb line
                    if 0.0 < tc < t:                      # it reaches the kerb before the road surface
                        # the ray's height above the road surface at the kerb line, from the plane offset only
                        zr = tc * dz - (a * tc * dx + b * tc * dy + c)
                        if zr < road[4]:                  # below the kerb's top: the vertical face
                            t = tc
                            face = True
                            sgn = -1.0 if du > 0 else 1.0  # the face looks back at the road
                            nlx = -road[1] * sgn
                            nly = road[0] * sgn
                        else:                             # above it: the raised sidewalk / terrain
                            t, _, gx, gy = _ground_t(dx, dy, den, c + road[4], off, bump_k, bump_phase, bump_amp)
            if t <= 0.0 or t > max_range or t >= depth[i, j]:
                continue
            depth[i, j] = t
            prim[i, j] = -2
            if face:
                normal[i, j, 0] = nlx
                normal[i, j, 1] = nly
                normal[i, j, 2] = 0.0
                continue
            nx = -(a + gx)
            ny = -(b + gy)
            nn = math.sqrt(nx * nx + ny * ny + 1.0)
            normal[i, j, 0] = nx / nn
            normal[i, j, 1] = ny / nn
            normal[i, j, 2] = 1.0 / nn


def angular_windows(center, radius, beam_elev, num_columns, az_offset):
    """Angular window of rays that can hit each bounding sphere.

    Args:
        center: (P, 3) bounding-sphere centres (LiDAR frame); radius: (P,).
        beam_elev: (B,) beam elevations in rad, sorted ascending or descending.
        num_columns: C; column c has azimuth ``az_offset + 2 pi c / C`` (from -pi).
    Returns:
        col0, ncol, beam0, beam1 (P,) int64 (inclusive beam range; ncol = 0 -> no rays).
    """
    center = np.asarray(center, np.float64).reshape(-1, 3)
    radius = np.asarray(radius, np.float64).reshape(-1) * 1.02 + 1e-3  # safety margin
    P = center.shape[0]
    C = int(num_columns)
    dstep = 2.0 * np.pi / C
    dxy = np.hypot(center[:, 0], center[:, 1])
    dist = np.linalg.norm(center, axis=1)
    az = np.arctan2(center[:, 1], center[:, 0])
    full_az = dxy <= radius
    half_az = np.where(full_az, np.pi, np.arcsin(np.clip(radius / np.maximum(dxy, 1e-9), 0, 1)))
    lo = az - half_az
    c_lo = np.floor((lo - (-np.pi + az_offset)) / dstep).astype(np.int64)
    c_hi = np.ceil((az + half_az - (-np.pi + az_offset)) / dstep).astype(np.int64)
    ncol = np.minimum(c_hi - c_lo + 1, C)
    col0 = np.mod(c_lo, C)
    col0[full_az] = 0
    ncol[full_az] = C

    elev = np.asarray(beam_elev, np.float64)
    el_c = np.arctan2(center[:, 2], dxy)
    inside = dist <= radius
    half_el = np.where(inside, np.pi, np.arcsin(np.clip(radius / np.maximum(dist, 1e-9), 0, 1)))
    e_lo = el_c - half_el
    e_hi = el_c + half_el
    in_win = (elev[None, :] >= e_lo[:, None]) & (elev[None, :] <= e_hi[:, None])  # (P, B)
    any_b = in_win.any(axis=1)
    B = elev.shape[0]
    beam0 = np.where(any_b, np.argmax(in_win, axis=1), 0).astype(np.int64)
    beam1 = np.where(any_b, B - 1 - np.argmax(in_win[:, ::-1], axis=1), -1).astype(np.int64)
    ncol[~any_b] = 0
    if P == 0:
        z = np.zeros(0, np.int64)
        return z, z.copy(), z.copy(), z.copy()
    return col0, ncol, beam0, beam1
