"""Point feature selection (OpenPCDet ``absolute_coordinates_encoding``).

``src_feature_list`` names the columns stored on disk, ``used_feature_list`` the columns fed to the
model; x, y, z must come first in both. ``used_feature_list: ['x', 'y', 'z']`` gives xyz-only input.
"""
import numpy as np

from pdmssd.config import ConfigError, Key

__all__ = ['POINT_FEATURE_ENCODING_KEYS', 'PointFeatureEncoder']

POINT_FEATURE_ENCODING_KEYS = {
    'encoding_type': Key('absolute_coordinates_encoding', 'how point features are encoded',
                         choices=['absolute_coordinates_encoding']),
    'used_feature_list': Key(['x', 'y', 'z', 'intensity'], 'point columns given to the model (x, y, z first)'),
    'src_feature_list': Key(['x', 'y', 'z', 'intensity'], 'point columns as stored on disk (x, y, z first)'),
}


class PointFeatureEncoder:
    """Selects ``used_feature_list`` columns of (N, len(src_feature_list)) points.

    Attributes: ``num_point_features`` (int, incl. xyz), ``src_num_features``.
    """

    def __init__(self, cfg, where='DATA_CONFIG.POINT_FEATURE_ENCODING'):
        src, used = list(cfg['src_feature_list']), list(cfg['used_feature_list'])
        for name, lst in (('src_feature_list', src), ('used_feature_list', used)):
            if lst[:3] != ['x', 'y', 'z']:
                raise ConfigError(f'{where}.{name} must start with x, y, z; got {lst}')
            if len(set(lst)) != len(lst):
                raise ConfigError(f'{where}.{name} has duplicate names: {lst}')
        missing = [f for f in used if f not in src]
        if missing:
            raise ConfigError(f'{where}.used_feature_list: {missing} not in src_feature_list {src}')
        self.src_feature_list, self.used_feature_list = src, used
        self.src_num_features = len(src)
        self.num_point_features = len(used)
        self._cols = np.array([src.index(f) for f in used], dtype=np.int64)

    def __call__(self, data_dict):
        """``points`` (N, src) -> (N, used); sets ``use_lead_xyz`` True."""
        pts = data_dict['points']
        if pts.shape[1] != self.src_num_features:
            raise ValueError(f"frame {data_dict.get('frame_id')}: points have {pts.shape[1]} columns but "
                             f'src_feature_list has {self.src_num_features} ({self.src_feature_list})')
        data_dict['points'] = np.ascontiguousarray(pts[:, self._cols], dtype=np.float32)
        data_dict['use_lead_xyz'] = True
        return data_dict
