# IA-SSD (Zhang et al., CVPR 2022) on KITTI, 3 classes. Numbers of the official IA-SSD config (IA-SSD.yaml of
# the authors' repository); 2,697,642 trainable parameters.
# The losses are the reference's, as trained for the published numbers (REFERENCE_RES_LOSS: True,
# CORNER_LOSS_ANCHOR: predicted). The two fixes (residual loss over positives only; corner loss decoded with the
# GT class's mean size) are switches: --set MODEL.POINT_HEAD.LOSS_CONFIG.REFERENCE_RES_LOSS False
# MODEL.POINT_HEAD.LOSS_CONFIG.CORNER_LOSS_ANCHOR gt (docs/pdm_ssd.md, "Loss switches").
CLASS_NAMES: ['Car', 'Pedestrian', 'Cyclist']

DATA_CONFIG:
    _BASE_CONFIG_: ../dataset_configs/kitti_dataset.yaml

    # IA-SSD is point based: no voxelisation; fixed 16384 points per frame (train and test).
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True
          # IA-SSD's box rule: keep a box if >= 1 of its 8 corners is inside the 3-D range.
          USE_CENTER_TO_FILTER: False
          MIN_NUM_CORNERS: 1
          CORNERS_USE_Z: True

        - NAME: sample_points
          NUM_POINTS: {'train': 16384, 'test': 16384}

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {'train': True, 'test': False}

MODEL:
    NAME: IASSD

    BACKBONE_3D:
        NAME: IASSD_Backbone
        SA_CONFIG:
            # layer:            SA0        SA1        SA2          SA3 (gather)  Vote        SA5 (centroid aggregation)
            LAYER_TYPE:         ['SA_Layer', 'SA_Layer', 'SA_Layer', 'SA_Layer', 'Vote_Layer', 'SA_Layer']
            NPOINT_LIST:        [4096, 1024, 512, 256, -1, -1]
            SAMPLE_METHOD_LIST: ['D-FPS', 'D-FPS', 'ctr_aware', 'ctr_aware', 'none', 'none']
            RADIUS_LIST:        [[0.2, 0.8], [0.8, 1.6], [1.6, 4.8], [], [], [4.8, 6.4]]
            NSAMPLE_LIST:       [[16, 32], [16, 32], [16, 32], [], [], [16, 32]]
            MLPS: [[[16, 16, 32], [32, 32, 64]],
                   [[64, 64, 128], [64, 96, 128]],
                   [[128, 128, 256], [128, 256, 256]],
                   [],
                   [128],
                   [[256, 256, 512], [256, 512, 1024]]]
            AGGREGATION_MLPS:   [[64], [128], [256], [], [], [512]]
            CONFIDENCE_MLPS:    [[], [128], [256], [], [], []]
            LAYER_INPUT:        [0, 1, 2, 3, 4, 3]
            CTR_INDEX:          [-1, -1, -1, -1, -1, 5]
            MAX_TRANSLATE_RANGE: [3.0, 3.0, 2.0]

    POINT_HEAD:
        NAME: IASSD_Head
        CLS_FC: [256, 256]
        REG_FC: [256, 256]

        TARGET_CONFIG:
            GT_EXTRA_WIDTH: [0.2, 0.2, 0.2]
            SA_EXTRA_WIDTH: [0.5, 0.5, 0.5]
            VOTE_EXTRA_WIDTH: [1.0, 1.0, 1.0]
            BOX_CODER: PointResidual_BinOri_Coder
            BOX_CODER_CONFIG:
                ANGLE_BIN_NUM: 12
                USE_MEAN_SIZE: True
                MEAN_SIZE: [[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]]

        LOSS_CONFIG:
            CENTERNESS_REGULARIZATION: True
            CENTERNESS_REGULARIZATION_SA: True
            CORNER_LOSS_REGULARIZATION: True
            BOX_REG_BETA: 0.1111111111111111
            REFERENCE_RES_LOSS: True
            CORNER_LOSS_ANCHOR: predicted
            LOSS_WEIGHTS:
                vote_weight: 1.0
                ins_aware_weight: [0.0, 1.0, 1.0]
                point_cls_weight: 1.0
                point_box_weight: 1.0
                corner_weight: 1.0
                dir_weight: 0.2
                code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]

    POST_PROCESSING:
        RECALL_THRESH_LIST: [0.3, 0.5, 0.7]
        SCORE_THRESH: 0.1
        OUTPUT_RAW_SCORE: False
        EVAL_METRIC: kitti
        NMS_CONFIG:
            MULTI_CLASSES_NMS: False
            NMS_TYPE: nms_gpu
            NMS_THRESH: 0.01
            NMS_PRE_MAXSIZE: 4096
            NMS_POST_MAXSIZE: 500

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 8
    NUM_EPOCHS: 80
    OPTIMIZER: adam_onecycle
    LR: 0.01
    WEIGHT_DECAY: 0.01
    MOMENTUM: 0.9
    MOMS: [0.95, 0.85]
    PCT_START: 0.4
    DIV_FACTOR: 10
    DECAY_STEP_LIST: [35, 45]
    LR_DECAY: 0.1
    LR_CLIP: 0.0000001
    LR_WARMUP: False
    WARMUP_EPOCH: 1
    GRAD_NORM_CLIP: 10
