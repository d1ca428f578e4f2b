"""Point Dilation (PD): project F4 points onto the BEV grid and dilate the occupancy with a k x k element.

The projection G(.) (paper Eq. 6) sums the features of the points that fall into one cell ("we sum their
features"); the occupied cells become the *dilation centres*. Dilation is done sparsely: every centre emits
k*k (centre, offset) pairs, which the feature filling turns into one contribution each. The set of cells those
pairs reach equals the binary dilation of the occupancy map by the all-ones k x k structuring element.
"""
import torch

from pdmssd.config import ConfigError
from pdmssd.models.model_utils.segment_sum import SegmentPlan


class BEVGrid:
    """The BEV cell grid: cell (ix, iy) covers x in [x_min + ix*sx, +sx), y in [y_min + iy*sy, +sy).

    Args:
        point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max).
        cell_size: (sx, sy) in metres; the range must be a whole number of cells.
    Attributes:
        W (cells along x), H (cells along y), num_cells = H*W. Dense maps are laid out (..., H, W).
    """

    def __init__(self, point_cloud_range, cell_size, where='MODEL.NECK'):
        pcr = [float(v) for v in point_cloud_range]
        if len(pcr) != 6 or pcr[3] <= pcr[0] or pcr[4] <= pcr[1]:
            raise ConfigError(f'{where}: POINT_CLOUD_RANGE must be [x_min, y_min, z_min, x_max, y_max, z_max] '
                              f'with max > min, got {point_cloud_range}')
        size = [float(v) for v in cell_size]
        if len(size) != 2 or min(size) <= 0:
            raise ConfigError(f'{where}.CELL_SIZE must be two positive numbers [sx, sy], got {cell_size}')
        nx, ny = (pcr[3] - pcr[0]) / size[0], (pcr[4] - pcr[1]) / size[1]
        if abs(nx - round(nx)) > 1e-4 or abs(ny - round(ny)) > 1e-4:
            raise ConfigError(f'{where}.CELL_SIZE {cell_size} does not divide the point cloud range '
                              f'{point_cloud_range} into whole cells ({nx:.4f} x {ny:.4f})')
        self.pc_range = pcr
        self.cell_size = size
        self.W, self.H = int(round(nx)), int(round(ny))
        self.num_cells = self.W * self.H

    def cell_of(self, xy):
        """Cell indices of metric points.

        Args:
            xy: (..., 2) metric (x, y).
        Returns:
            ix, iy (..., ) long, and inside (..., ) bool. Points on the max boundary (the range masks are
            inclusive) go to the last cell; points outside the range, or not finite, are not inside.
        """
        x, y = xy[..., 0], xy[..., 1]
        inside = (x >= self.pc_range[0]) & (x <= self.pc_range[3]) & (y >= self.pc_range[1]) & \
                 (y <= self.pc_range[4]) & torch.isfinite(x) & torch.isfinite(y)
        ix = torch.floor((x - self.pc_range[0]) / self.cell_size[0]).clamp(0, self.W - 1)
        iy = torch.floor((y - self.pc_range[1]) / self.cell_size[1]).clamp(0, self.H - 1)
        ix = torch.where(inside, ix, torch.zeros_like(ix)).long()
        iy = torch.where(inside, iy, torch.zeros_like(iy)).long()
        return ix, iy, inside

    def cell_centers(self, cell_index):
        """Metric (x, y) centres of flat cell indices iy*W + ix. (...,) long -> (..., 2) float."""
        ix = (cell_index % self.W).float()
        iy = torch.div(cell_index, self.W, rounding_mode='floor').float()
        x = self.pc_range[0] + (ix + 0.5) * self.cell_size[0]
        y = self.pc_range[1] + (iy + 0.5) * self.cell_size[1]
        return torch.stack([x, y], dim=-1)


def structuring_offsets(size, device=None):
    """Offsets (dx, dy) of the all-ones size x size structuring element, row-major over (dy, dx).

    Returns:
        (size*size, 2) long tensor; the zero offset is at index size*size // 2.
    """
    if not isinstance(size, int) or size < 1 or size % 2 == 0:
        raise ConfigError(f'MODEL.NECK.STRUCTURE_SIZE must be an odd positive integer, got {size!r}')
    r = size // 2
    d = torch.arange(-r, r + 1, device=device)
    dy, dx = torch.meshgrid(d, d, indexing='ij')
    return torch.stack([dx.reshape(-1), dy.reshape(-1)], dim=-1)


def project_points(grid, xyz, features):
    """Projection G(.): sum point features per occupied BEV cell.

    Args:
        grid: :class:`BEVGrid`.
        xyz: (B, N, 3) point coordinates (F4).
        features: (B, N, C) point features (F4).
    Returns:
        dict with, for the M occupied cells of the whole batch (sorted by batch, then cell index):
          ``cell_batch`` (M,) long, ``cell_index`` (M,) long (iy*W + ix), ``cell_features`` (M, C) summed
          (differentiable), ``cell_z`` (M,) mean z of the cell's points, ``cell_count`` (M,) points per cell,
          ``point_cell`` (B, N) long row of each point in the M cells, -1 if the point was not projected.
    """
    B, N, _ = xyz.shape
    ix, iy, inside = grid.cell_of(xyz[..., :2])
    batch = torch.arange(B, device=xyz.device)[:, None].expand(B, N)
    key = (batch * grid.num_cells + iy * grid.W + ix)[inside]
    uniq, inverse = torch.unique(key, sorted=True, return_inverse=True)
    # M <= B*N, the bound an exported graph needs (there M is a data-dependent size); always true in eager
    torch._check(uniq.shape[0] <= B * N)
    # a deterministic sum in point order (not a scatter-add): a frame's cells get the same bits alone or in a batch
    plan = SegmentPlan(inverse, uniq.numel())
    feats = plan.sum(features[inside])                                                     # differentiable sum
    count = plan.count(xyz.dtype)
    zsum = plan.sum(xyz[..., 2][inside].detach())
    point_cell = torch.full((B, N), -1, dtype=torch.long, device=xyz.device)
    point_cell[inside] = inverse
    return {
        'cell_batch': torch.div(uniq, grid.num_cells, rounding_mode='floor'),
        'cell_index': uniq % grid.num_cells,
        'cell_features': feats,
        'cell_z': zsum / count.clamp_min(1),
        'cell_count': count,
        'point_cell': point_cell,
    }


def dilate_cells(grid, cell_batch, cell_index, offsets):
    """Sparse dilation: the target cell of every (centre, offset) pair.

    Args:
        grid: :class:`BEVGrid`.
        cell_batch, cell_index: (M,) long, the dilation centres.
        offsets: (K2, 2) long offsets (dx, dy) in cells.
    Returns:
        target (M, K2) long flat index into B*H*W (b*H*W + iy*W + ix; 0 where invalid) and
        valid (M, K2) bool (the target lies inside the grid).
    """
    ix = (cell_index % grid.W)[:, None] + offsets[None, :, 0]
    iy = torch.div(cell_index, grid.W, rounding_mode='floor')[:, None] + offsets[None, :, 1]
    valid = (ix >= 0) & (ix < grid.W) & (iy >= 0) & (iy < grid.H)
    target = cell_batch[:, None] * grid.num_cells + iy * grid.W + ix
    return torch.where(valid, target, torch.zeros_like(target)), valid


def occupancy_map(grid, batch_size, cell_batch, cell_index):
    """Dense binary occupancy (B, H, W) bool of the dilation centres (for masks, tests and visualisation)."""
    occ = torch.zeros(batch_size * grid.num_cells, dtype=torch.bool, device=cell_index.device)
    occ[cell_batch * grid.num_cells + cell_index] = True
    return occ.view(batch_size, grid.H, grid.W)
