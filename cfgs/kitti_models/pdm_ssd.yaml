# PDM-SSD (Liang et al.), joint learning "PDM-SSD(J)" on KITTI, 3 classes: IA-SSD backbone + Point Dilation
# neck + hybrid head. Everything not set here comes from ia_ssd.yaml (which inherits the KITTI dataset config), so
# the backbone, vote layer, targets, losses, post-processing and optimiser are IA-SSD's, as in the paper.
# Auxiliary learning "PDM-SSD(A)" is pdm_ssd_aux.yaml (MODEL.NECK.MODE: auxiliary, nothing else changes).
# Ablations (paper Tables 5/6 and the choices of docs/pdm_ssd.md), e.g.
#   --set MODEL.NECK.SH_DEGREE 2            (2 / 3 / 4 -> 9 / 16 / 25 SH coefficients)
#   --set MODEL.NECK.FUSION straight        (split / straight)
#   --set MODEL.NECK.STRUCTURE_SIZE 3       (k of the k x k structuring element)
#   --set MODEL.POINT_HEAD.NUM_PSEUDO_CENTERS 128
#   --set MODEL.NECK.HEATMAP.LOSS_REGION all
_BASE_CONFIG_: ia_ssd.yaml

DATA_CONFIG:
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['placeholder']
        AUG_CONFIG_LIST:
            # The paper pastes "15 cars" with GT sampling; its authors trained in OpenPCDet, whose KITTI dataset
            # config pastes 15 of each class. We take 15 per class (IA-SSD: Car 20 / Ped 15 / Cyc 15). Change with
            # --set DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST.0.SAMPLE_GROUPS "['Car:15']".
            - NAME: gt_sampling
              USE_ROAD_PLANE: True
              DB_INFO_PATH: ['kitti_dbinfos_train.pkl']
              PREPARE:
                  filter_by_min_points: ['Car:5', 'Pedestrian:5', 'Cyclist:5']
                  filter_by_difficulty: [-1]
              SAMPLE_GROUPS: ['Car:15', 'Pedestrian:15', 'Cyclist:15']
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

MODEL:
    NAME: PDMSSD

    NECK:
        NAME: PDMNeck
        MODE: joint                 # joint | auxiliary: the only difference between PDM-SSD(J) and PDM-SSD(A)
        CELL_SIZE: [0.4, 0.4]       # with POINT_CLOUD_RANGE [0, -40, -3, 70.4, 40, 1]: 176 x 200 cells
        STRUCTURE_SIZE: 5           # 5 x 5 all-ones structuring element
        SH_DEGREE: 3                # 16 real SH coefficients
        SH_FC: [128]
        SCALE_FC: [128]
        SCALE_EPS: 0.01
        FUSION: split               # split (C_bev = 128) | straight (C_bev = 256)
        HEATMAP:
            NUM_FILTERS: [64, 64]
            INIT_STD: 0.01
            BIAS_INIT: -2.19
            LOSS_REGION: occupied   # occupied (sparse heatmap, covered cells only) | all
            MIN_OVERLAP: 0.1
            MIN_RADIUS: 2
            FOCAL_ALPHA: 2.0
            FOCAL_BETA: 4.0
            LOSS_WEIGHT: 1.0

    POINT_HEAD:
        NAME: PDM_HybridHead
        NUM_PSEUDO_CENTERS: 256     # K: 256 votes + 256 pseudo centres = 512 centres
        PEAK_MAXPOOL: False         # 3x3 max-pool peak suppression before the top-K
        ATTENTION_REDUCTION: 8      # SE gate on the 512 + C_bev fused features

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 16          # paper: batch 16 on one GPU (IA-SSD: 8 per GPU); the rest is IA-SSD's recipe
