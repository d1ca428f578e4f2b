# The KITTI data pipeline for training on synthetic scans (tools/make_synthetic_kitti.py) that are to detect on
# real ones: kitti_dataset.yaml with the domain-robustness augmentors after IA-SSD's list (docs/synthetic.md,
# "Training for real scans"). The CPU configs (ia_ssd_cpu.yaml, pdm_ssd_cpu.yaml) use it. Defaults chosen before
# any run that measured them; each is ablated by removing it (--set ... or DISABLE_AUG_LIST), e.g.
#   --set DATA_CONFIG.DATA_AUGMENTOR.DISABLE_AUG_LIST "['random_intensity_drop']"
_BASE_CONFIG_: kitti_dataset.yaml

DATA_AUGMENTOR:
    DISABLE_AUG_LIST: ['placeholder']
    AUG_CONFIG_LIST:
        - NAME: gt_sampling
          USE_ROAD_PLANE: True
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

        # Statistical normalisation (Wang et al., CVPR 2020): off (no class listed). The generator draws every
        # size around KITTI's class means, so the target-minus-source delta is zero by construction; list a class
        # to use it on another source, e.g. SIZE_DELTA: {Car: [-0.1, 0.0, 0.0]}.
        - NAME: object_size_normalization
          SIZE_DELTA: {}

        # ST3D's random object scaling (Yang et al., CVPR 2021): +-10 % per object, about its bottom centre.
        - NAME: random_object_scaling
          SCALE_UNIFORM_NOISE: [0.9, 1.1]

        - NAME: random_world_flip
          ALONG_AXIS_LIST: ['x']

        - NAME: random_world_rotation
          WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]

        - NAME: random_world_scaling
          WORLD_SCALE_RANGE: [0.95, 1.05]

        # Global z noise: 5 cm, the order of the frame-to-frame spread of the road height under the sensor.
        - NAME: random_world_translation
          NOISE_TRANSLATE_STD: [0.0, 0.0, 0.05]

        # Reflectance zeroed for 0-20 % of the points per frame (real frames: ~17 % zeros, synthetic ~5 %).
        - NAME: random_intensity_drop
          DROP_SHARE: [0.0, 0.2]
