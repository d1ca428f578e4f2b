"""OpenPCDet-style config files for the interoperability tests, written from the documented key lists of
OpenPCDet 0.6's ``tools/cfgs/dataset_configs/kitti_dataset.yaml`` and the IA-SSD repository's
``tools/cfgs/kitti_models/IA-SSD.yaml`` (values as listed in docs/openpcdet_plugin.md), in OpenPCDet's folder layout:
``<root>/tools/cfgs/{dataset_configs,kitti_models}/``, with ``_BASE_CONFIG_`` relative to ``tools/``."""
import copy
import os

import yaml

# OpenPCDet 0.6 KITTI dataset config: points -> voxels pipeline (the point models override DATA_PROCESSOR).
KITTI_DATASET = {
    'DATASET': 'KittiDataset',
    'DATA_PATH': '../data/kitti',
    'POINT_CLOUD_RANGE': [0, -40, -3, 70.4, 40, 1],
    'DATA_SPLIT': {'train': 'train', 'test': 'val'},
    'INFO_PATH': {'train': ['kitti_infos_train.pkl'], 'test': ['kitti_infos_val.pkl']},
    'GET_ITEM_LIST': ['points'],
    'FOV_POINTS_ONLY': True,
    'DATA_AUGMENTOR': {
        'DISABLE_AUG_LIST': ['placeholder'],
        'AUG_CONFIG_LIST': [
            {'NAME': 'gt_sampling', 'USE_ROAD_PLANE': True, 'DB_INFO_PATH': ['kitti_dbinfos_train.pkl'],
             'PREPARE': {'filter_by_min_points': ['Car:5', 'Pedestrian:5', 'Cyclist:5'],
                         'filter_by_difficulty': [-1]},
             'SAMPLE_GROUPS': ['Car:20', 'Pedestrian:15', 'Cyclist:15'], 'NUM_POINT_FEATURES': 4,
             'DATABASE_WITH_FAKELIDAR': False, 'REMOVE_EXTRA_WIDTH': [0.0, 0.0, 0.0], 'LIMIT_WHOLE_SCENE': True},
            {'NAME': 'random_world_flip', 'ALONG_AXIS_LIST': ['x']},
            {'NAME': 'random_world_rotation', 'WORLD_ROT_ANGLE': [-0.78539816, 0.78539816]},
            {'NAME': 'random_world_scaling', 'WORLD_SCALE_RANGE': [0.95, 1.05]},
        ]},
    'POINT_FEATURE_ENCODING': {'encoding_type': 'absolute_coordinates_encoding',
                               'used_feature_list': ['x', 'y', 'z', 'intensity'],
                               'src_feature_list': ['x', 'y', 'z', 'intensity']},
    'DATA_PROCESSOR': [
        {'NAME': 'mask_points_and_boxes_outside_range', 'REMOVE_OUTSIDE_BOXES': True},
        {'NAME': 'shuffle_points', 'SHUFFLE_ENABLED': {'train': True, 'test': False}},
        {'NAME': 'transform_points_to_voxels', 'VOXEL_SIZE': [0.05, 0.05, 0.1], 'MAX_POINTS_PER_VOXEL': 5,
         'MAX_NUMBER_OF_VOXELS': {'train': 16000, 'test': 40000}},
    ],
}

_POINT_PROCESSORS = [
    {'NAME': 'mask_points_and_boxes_outside_range', 'REMOVE_OUTSIDE_BOXES': True},
    {'NAME': 'sample_points', 'NUM_POINTS': {'train': 16384, 'test': 16384}},
    {'NAME': 'shuffle_points', 'SHUFFLE_ENABLED': {'train': True, 'test': False}},
]

_IASSD_SAMPLE_METHODS = [['D-FPS'], ['D-FPS'], ['ctr_aware'], ['ctr_aware'], [], []]

# The IA-SSD repository's model config, in its own (OpenPCDet) forms: nested per-layer lists, lower-case coder keys,
# ASSIGN_METHOD, loss names.
IASSD_MODEL = {
    'CLASS_NAMES': ['Car', 'Pedestrian', 'Cyclist'],
    'DATA_CONFIG': {'_BASE_CONFIG_': 'cfgs/dataset_configs/kitti_dataset.yaml',
                    'DATA_PROCESSOR': _POINT_PROCESSORS},
    'MODEL': {
        'NAME': 'IASSD',
        'BACKBONE_3D': {
            'NAME': 'IASSD_Backbone',
            'SA_CONFIG': {
                'NPOINT_LIST': [[4096], [1024], [512], [256], [-1], [256]],
                'SAMPLE_RANGE_LIST': [[-1], [-1], [-1], [-1], [-1], [-1]],
                'SAMPLE_METHOD_LIST': _IASSD_SAMPLE_METHODS,
                'RADIUS_LIST': [[0.2, 0.8], [0.8, 1.6], [1.6, 4.8], [], [], [4.8, 6.4]],
                'NSAMPLE_LIST': [[16, 32], [16, 32], [16, 32], [], [], [16, 32]],
                'MLPS': [[[16, 16, 32], [32, 32, 64]], [[64, 64, 128], [64, 96, 128]],
                         [[128, 128, 256], [128, 256, 256]], [], [128], [[256, 256, 512], [256, 512, 1024]]],
                'LAYER_TYPE': ['SA_Layer', 'SA_Layer', 'SA_Layer', 'SA_Layer', 'Vote_Layer', 'SA_Layer'],
                'DILATED_GROUP': [False] * 6,
                'AGGREGATION_MLPS': [[64], [128], [256], [256], [], [512]],
                'CONFIDENCE_MLPS': [[], [128], [256], [], [], []],
                'LAYER_INPUT': [0, 1, 2, 3, 4, 3],
                'CTR_INDEX': [-1, -1, -1, -1, -1, 5],
                'MAX_TRANSLATE_RANGE': [3.0, 3.0, 2.0],
            }},
        'POINT_HEAD': {
            'NAME': 'IASSD_Head', 'CLS_FC': [256, 256], 'REG_FC': [256, 256], 'CLASS_AGNOSTIC': False,
            'USE_POINT_FEATURES_BEFORE_FUSION': False,
            'TARGET_CONFIG': {
                'INS_AWARE_ASSIGN': True, 'GT_EXTRA_WIDTH': [0.2, 0.2, 0.2],
                'ASSIGN_METHOD': {'NAME': 'extend_gt', 'ASSIGN_TYPE': 'centers_origin',
                                  'EXTRA_WIDTH': [1.0, 1.0, 1.0], 'FG_PC_IGNORE': False},
                'BOX_CODER': 'PointResidual_BinOri_Coder',
                'BOX_CODER_CONFIG': {'angle_bin_num': 12, 'use_mean_size': True,
                                     'mean_size': [[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]]}},
            'LOSS_CONFIG': {
                'LOSS_CLS': 'WeightedCrossEntropy', 'LOSS_REG': 'WeightedSmoothL1Loss',
                'LOSS_INS': 'WeightedCrossEntropy', 'SAMPLE_METHOD_LIST': _IASSD_SAMPLE_METHODS,
                'LOSS_VOTE_TYPE': 'none', 'CORNER_LOSS_REGULARIZATION': True, 'CENTERNESS_REGULARIZATION': True,
                'CENTERNESS_REGULARIZATION_SA': True,
                'LOSS_WEIGHTS': {'ins_aware_weight': [0, 1.0, 1.0], 'vote_weight': 1.0, 'point_cls_weight': 1.0,
                                 'point_box_weight': 1.0, 'corner_weight': 1.0,
                                 'code_weights': [1.0, 1.0, 1.0, 1.0, 1.0, 1.0], 'dir_weight': 0.2}}},
        'POST_PROCESSING': {
            'RECALL_MODE': 'normal', 'RECALL_THRESH_LIST': [0.3, 0.5, 0.7], 'SCORE_THRESH': 0.1,
            'OUTPUT_RAW_SCORE': False, 'EVAL_METRIC': 'kitti',
            'NMS_CONFIG': {'MULTI_CLASSES_NMS': False, 'NMS_TYPE': 'nms_gpu', 'NMS_THRESH': 0.01,
                           'NMS_PRE_MAXSIZE': 4096, 'NMS_POST_MAXSIZE': 500}},
    },
    'OPTIMIZATION': {
        'BATCH_SIZE_PER_GPU': 8, 'NUM_EPOCHS': 80, 'OPTIMIZER': 'adam_onecycle', 'LR': 0.01, 'WEIGHT_DECAY': 0.01,
        'MOMENTUM': 0.9, 'MOMS': [0.95, 0.85], 'PCT_START': 0.4, 'DIV_FACTOR': 10, 'DECAY_STEP_LIST': [35, 45],
        'LR_DECAY': 0.1, 'LR_CLIP': 0.0000001, 'LR_WARMUP': False, 'WARMUP_EPOCH': 1, 'GRAD_NORM_CLIP': 10},
}


def _dump(path, data):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, 'w') as f:
        yaml.safe_dump(data, f, sort_keys=False)
    return str(path)


def write_openpcdet_tree(root, models=None):
    """Write ``<root>/tools/cfgs/dataset_configs/kitti_dataset.yaml`` and the model configs ``{file name: dict}``
    (default: IA-SSD.yaml) under ``<root>/tools/cfgs/kitti_models/``. Returns {file name: path}."""
    tools = os.path.join(str(root), 'tools')
    paths = {'kitti_dataset.yaml': _dump(os.path.join(tools, 'cfgs', 'dataset_configs', 'kitti_dataset.yaml'),
                                         KITTI_DATASET)}
    for name, data in (models or {'IA-SSD.yaml': IASSD_MODEL}).items():
        paths[name] = _dump(os.path.join(tools, 'cfgs', 'kitti_models', name), data)
    return paths


def iassd_model(**over):
    """A deep copy of IASSD_MODEL with top-level sections replaced."""
    cfg = copy.deepcopy(IASSD_MODEL)
    cfg.update(over)
    return cfg
