CUSTOM_IMPORTS: []
CLASS_NAMES: [Car, Pedestrian, Cyclist]
DATA_CONFIG:
  DATASET: KittiDataset
  DATA_PATH: data/kitti
  POINT_CLOUD_RANGE: [0, -40, -3, 70.4, 40, 1]
  DATA_SPLIT: {train: train, test: val}
  INFO_PATH:
    train: [kitti_infos_train.pkl]
    test: [kitti_infos_val.pkl]
  GET_ITEM_LIST: [points]
  POINT_FEATURE_ENCODING:
    encoding_type: absolute_coordinates_encoding
    used_feature_list: [x, y, z, intensity]
    src_feature_list: [x, y, z, intensity]
  DATA_AUGMENTOR:
    DISABLE_AUG_LIST: [placeholder]
    AUG_CONFIG_LIST:
    - NAME: gt_sampling
      DB_INFO_PATH: [kitti_dbinfos_train.pkl]
      PREPARE:
        filter_by_min_points: ['Car:5', 'Pedestrian:5', 'Cyclist:5']
        filter_by_difficulty: [-1]
      SAMPLE_GROUPS: ['Car:20', 'Pedestrian:15', 'Cyclist:15']
      NUM_POINT_FEATURES: 4
      DATABASE_WITH_FAKELIDAR: false
      REMOVE_EXTRA_WIDTH: [0.0, 0.0, 0.0]
      LIMIT_WHOLE_SCENE: true
      USE_ROAD_PLANE: true
      POINT_CACHE_MB: 256
    - NAME: object_size_normalization
      SIZE_DELTA: {}
    - NAME: random_object_scaling
      SCALE_UNIFORM_NOISE: [0.9, 1.1]
    - NAME: random_world_flip
      ALONG_AXIS_LIST: [x]
      PROBABILITY: 0.5
    - NAME: random_world_rotation
      WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]
    - NAME: random_world_scaling
      WORLD_SCALE_RANGE: [0.95, 1.05]
    - NAME: random_world_translation
      NOISE_TRANSLATE_STD: [0.0, 0.0, 0.05]
    - NAME: random_intensity_drop
      DROP_SHARE: [0.0, 0.2]
      FEATURE_INDEX: 3
  DATA_PROCESSOR:
  - {NAME: mask_points_and_boxes_outside_range, REMOVE_OUTSIDE_BOXES: true, USE_CENTER_TO_FILTER: false,
    MIN_NUM_CORNERS: 1, CORNERS_USE_Z: true, FILTER_Z: false}
  - NAME: sample_points
    NUM_POINTS: {train: 4096, test: 4096}
    FAR_DISTANCE: 40.0
  - NAME: shuffle_points
    SHUFFLE_ENABLED: {train: true, test: false}
  RESAMPLE_EMPTY_FRAMES: false
  EMPTY_FRAME_POLICY: dummy_point
  NONFINITE_POINTS: drop
  TEST_SEED: 0
  FOV_POINTS_ONLY: true
  NUM_SRC_FEATURES: 4
MODEL:
  NAME: PDMSSD
  BACKBONE_3D:
    NAME: IASSD_Backbone
    SA_CONFIG:
      LAYER_TYPE: [SA_Layer, SA_Layer, SA_Layer, SA_Layer, Vote_Layer, SA_Layer]
      NPOINT_LIST: [1024, 256, 128, 64, -1, -1]
      SAMPLE_METHOD_LIST: [D-FPS, D-FPS, ctr_aware, ctr_aware, none, none]
      RADIUS_LIST:
      - [0.2, 0.8]
      - [0.8, 1.6]
      - [1.6, 4.8]
      - []
      - []
      - [4.8, 6.4]
      NSAMPLE_LIST:
      - [8, 16]
      - [8, 16]
      - [8, 16]
      - []
      - []
      - [8, 16]
      MLPS:
      - - [8, 8, 16]
        - [16, 16, 32]
      - - [32, 32, 64]
        - [32, 48, 64]
      - - [64, 64, 128]
        - [64, 96, 128]
      - []
      - [64]
      - - [128, 128, 256]
        - [128, 192, 256]
      AGGREGATION_MLPS:
      - [32]
      - [64]
      - [128]
      - []
      - []
      - [256]
      CONFIDENCE_MLPS:
      - []
      - [64]
      - [128]
      - []
      - []
      - []
      LAYER_INPUT: [0, 1, 2, 3, 4, 3]
      CTR_INDEX: [-1, -1, -1, -1, -1, 5]
      MAX_TRANSLATE_RANGE: [3.0, 3.0, 2.0]
    USED_FEATURE_CHANNELS: -1
    NUM_CLASS: null
  POINT_HEAD:
    NAME: PDM_HybridHead
    CLS_FC: [128, 128]
    REG_FC: [128, 128]
    TARGET_CONFIG:
      GT_EXTRA_WIDTH: [0.2, 0.2, 0.2]
      SA_EXTRA_WIDTH: [0.5, 0.5, 0.5]
      VOTE_EXTRA_WIDTH: [1.0, 1.0, 1.0]
      BOX_CODER: PointResidual_BinOri_Coder
      BOX_CODER_CONFIG:
        ANGLE_BIN_NUM: 12
        USE_MEAN_SIZE: true
        MEAN_SIZE:
        - [3.9, 1.6, 1.56]
        - [0.8, 0.6, 1.73]
        - [1.76, 0.6, 1.73]
    LOSS_CONFIG:
      LOSS_WEIGHTS:
        vote_weight: 1.0
        ins_aware_weight: [0.0, 1.0, 1.0]
        point_cls_weight: 1.0
        point_box_weight: 1.0
        corner_weight: 1.0
        dir_weight: 0.2
        code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      CENTERNESS_REGULARIZATION: true
      CENTERNESS_REGULARIZATION_SA: true
      CORNER_LOSS_REGULARIZATION: true
      BOX_REG_BETA: 0.1111111111111111
      REFERENCE_RES_LOSS: true
      CORNER_LOSS_ANCHOR: predicted
    WARN_NO_POSITIVE_ITERS: 200
    NUM_PSEUDO_CENTERS: 64
    PEAK_MAXPOOL: false
    ATTENTION_REDUCTION: 8
  POST_PROCESSING:
    RECALL_MODE: normal
    RECALL_THRESH_LIST: [0.3, 0.5, 0.7]
    SCORE_THRESH: 0.1
    OUTPUT_RAW_SCORE: false
    EVAL_METRIC: kitti
    NMS_CONFIG: {MULTI_CLASSES_NMS: false, NMS_TYPE: nms_gpu, NMS_THRESH: 0.01, NMS_PRE_MAXSIZE: 4096,
      NMS_POST_MAXSIZE: 500}
  NECK:
    NAME: PDMNeck
    MODE: joint
    CELL_SIZE: [0.8, 0.8]
    STRUCTURE_SIZE: 5
    SH_DEGREE: 3
    SH_FC: [64]
    SCALE_FC: [64]
    SCALE_EPS: 0.01
    SCALE_TYPE: isotropic
    FUSION: split
    HEATMAP:
      NUM_FILTERS: [32, 32]
      INIT_STD: 0.01
      BIAS_INIT: -2.19
      LOSS_REGION: occupied
      MIN_OVERLAP: 0.1
      MIN_RADIUS: 2
      FOCAL_ALPHA: 2.0
      FOCAL_BETA: 4.0
      LOSS_WEIGHT: 1.0
OPTIMIZATION:
  BATCH_SIZE_PER_GPU: 2
  NUM_EPOCHS: 16
  OPTIMIZER: adam_onecycle
  LR: 0.01
  WEIGHT_DECAY: 0.01
  MOMENTUM: 0.9
  MOMS: [0.95, 0.85]
  PCT_START: 0.4
  DIV_FACTOR: 10
  DECAY_STEP_LIST: [35, 45]
  LR_DECAY: 0.1
  LR_CLIP: 1.0e-07
  LR_WARMUP: false
  WARMUP_EPOCH: 1
  GRAD_NORM_CLIP: 10
  GRAD_ACCUMULATION: 1
  LR_SCALE_RULE: sqrt
  LR_REFERENCE_BATCH: 16
  NAN_POLICY: skip
  NAN_MAX_CONSECUTIVE: 20
