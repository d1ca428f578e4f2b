# KITTI 3-class data pipeline with IA-SSD's settings (docs/data.md; every key: pdmssd.datasets.KittiDataset.CONFIG_KEYS).
# DATA_PATH is relative to the working directory (tools/train.py --data-path / root_path override it).
DATASET: 'KittiDataset'
DATA_PATH: 'data/kitti'

POINT_CLOUD_RANGE: [0, -40, -3, 70.4, 40, 1]

DATA_SPLIT: {
    'train': train,
    'test': val
}

INFO_PATH: {
    'train': [kitti_infos_train.pkl],
    'test': [kitti_infos_val.pkl],
}

GET_ITEM_LIST: ["points"]
FOV_POINTS_ONLY: True

# Frames are never dropped silently: no GT after augmentation -> kept (RESAMPLE_EMPTY_FRAMES: False);
# no point in range -> one dummy point + warning; NaN/inf points -> dropped + warning.
RESAMPLE_EMPTY_FRAMES: False
EMPTY_FRAME_POLICY: dummy_point
NONFINITE_POINTS: drop

DATA_AUGMENTOR:
    DISABLE_AUG_LIST: ['placeholder']
    AUG_CONFIG_LIST:
        - NAME: gt_sampling
          USE_ROAD_PLANE: True          # needs training/planes/*.txt; set False without them
          DB_INFO_PATH:
              - kitti_dbinfos_train.pkl
          PREPARE: {
             filter_by_min_points: ['Car:5', 'Pedestrian:5', 'Cyclist:5'],
             filter_by_difficulty: [-1],
          }
          SAMPLE_GROUPS: ['Car:20', 'Pedestrian:15', 'Cyclist:15']
          NUM_POINT_FEATURES: 4
          DATABASE_WITH_FAKELIDAR: False
          REMOVE_EXTRA_WIDTH: [0.0, 0.0, 0.0]
          LIMIT_WHOLE_SCENE: True

        - NAME: random_world_flip
          ALONG_AXIS_LIST: ['x']

        - NAME: random_world_rotation
          WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]

        - NAME: random_world_scaling
          WORLD_SCALE_RANGE: [0.95, 1.05]

POINT_FEATURE_ENCODING: {
    encoding_type: absolute_coordinates_encoding,
    used_feature_list: ['x', 'y', 'z', 'intensity'],
    src_feature_list: ['x', 'y', 'z', 'intensity'],
}

# IA-SSD's processor list (no voxelisation): range mask with IA-SSD's box rule (>= 1 corner inside
# the 3-D range), 16384 points per frame (far points >= 40 m kept, padding with replacement), shuffle in train.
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
