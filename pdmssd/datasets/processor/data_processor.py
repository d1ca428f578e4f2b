"""The data processor: ``DATA_CONFIG.DATA_PROCESSOR`` entries applied in order (train and test)."""
from pdmssd.registry import PROCESSORS

__all__ = ['DataProcessor']


class DataProcessor:
    """Builds the processors of a resolved ``DATA_PROCESSOR`` list.

    Args:
        cfg_list: list of resolved processor configs (``NAME`` + keys).
        point_cloud_range: (6,) array.
        training: selects per-mode values (``{train: .., test: ..}``).
        empty_frame_policy: see :mod:`.point_processors`.
    """

    def __init__(self, cfg_list, point_cloud_range, training, empty_frame_policy='dummy_point', num_point_features=None):
        self.names = [c['NAME'] for c in cfg_list]
        self.processors = [PROCESSORS.build(c, point_cloud_range=point_cloud_range, training=training,
                                            empty_frame_policy=empty_frame_policy,
                                            num_point_features=num_point_features) for c in cfg_list]

    def __call__(self, data_dict, rng):
        for proc in self.processors:
            data_dict = proc(data_dict, rng)
        return data_dict
