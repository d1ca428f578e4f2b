# LiDAR-only custom dataset (docs/custom_dataset.md; keys: pdmssd.datasets.CustomDataset.CONFIG_KEYS).
# Create the infos with: python tools/create_custom_infos.py --data-path data/custom --num-features 4
DATASET: 'CustomDataset'
DATA_PATH: 'data/custom'

POINT_CLOUD_RANGE: [-70.4, -40, -3, 70.4, 40, 1]

DATA_SPLIT: {
    'train': train,
    'test': val
}

INFO_PATH: {
    'train': [custom_infos_train.pkl],
    'test': [custom_infos_val.pkl],
}

# Evaluation scores each custom class as this KITTI class (3D/BEV AP only).
MAP_CLASS_TO_KITTI: {
    'Vehicle': 'Car',
    'Pedestrian': 'Pedestrian',
    'Cyclist': 'Cyclist',
}

RESAMPLE_EMPTY_FRAMES: False
EMPTY_FRAME_POLICY: dummy_point
NONFINITE_POINTS: drop

DATA_AUGMENTOR:
    DISABLE_AUG_LIST: ['placeholder']
    AUG_CONFIG_LIST:
        - NAME: gt_sampling
          USE_ROAD_PLANE: False
          DB_INFO_PATH:
              - custom_dbinfos_train.pkl
          PREPARE: {
             filter_by_min_points: ['Vehicle:5', 'Pedestrian:5', 'Cyclist:5'],
          }
          SAMPLE_GROUPS: ['Vehicle:20', 'Pedestrian:15', 'Cyclist:15']
          NUM_POINT_FEATURES: 4          # = len(src_feature_list)
          DATABASE_WITH_FAKELIDAR: False
          REMOVE_EXTRA_WIDTH: [0.0, 0.0, 0.0]
          LIMIT_WHOLE_SCENE: True

        - NAME: random_world_flip
          ALONG_AXIS_LIST: ['x']

        - NAME: random_world_rotation
          WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]

        - NAME: random_world_scaling
          WORLD_SCALE_RANGE: [0.95, 1.05]

# xyz-only input: used_feature_list: ['x', 'y', 'z'] (src_feature_list must still describe the files).
POINT_FEATURE_ENCODING: {
    encoding_type: absolute_coordinates_encoding,
    used_feature_list: ['x', 'y', 'z', 'intensity'],
    src_feature_list: ['x', 'y', 'z', 'intensity'],
}

DATA_PROCESSOR:
    - NAME: mask_points_and_boxes_outside_range
      REMOVE_OUTSIDE_BOXES: True
      USE_CENTER_TO_FILTER: False
      MIN_NUM_CORNERS: 1
      CORNERS_USE_Z: True

    - NAME: sample_points
      NUM_POINTS: {
        'train': 16384,
        'test': 16384
      }

    - NAME: shuffle_points
      SHUFFLE_ENABLED: {
        'train': True,
        'test': False
      }
