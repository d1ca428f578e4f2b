"""Config system and registry: inheritance, --set, unknown keys, did-you-mean errors."""
import os

import pytest
import yaml

from pdmssd import config as C
from pdmssd.config import REQUIRED, ConfigError, Key
from pdmssd.registry import Registry


def _write(path, data):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, 'w') as f:
        yaml.safe_dump(data, f)
    return str(path)


# ------------------------------------------------------------------------------------------ registry
def test_registry_register_get_build():
    reg = Registry('THINGS')

    @reg.register()
    class Alpha:
        def __init__(self, cfg, extra=0):
            self.cfg, self.extra = cfg, extra

    @reg.register('beta_named')
    class Beta:
        pass

    assert reg.get('Alpha') is Alpha and reg.get('beta_named') is Beta
    assert 'Alpha' in reg and reg.keys() == ['Alpha', 'beta_named']
    obj = reg.build({'NAME': 'Alpha'}, extra=3)
    assert obj.extra == 3 and obj.cfg['NAME'] == 'Alpha'


def test_registry_miss_suggests_and_lists():
    reg = Registry('NECKS')

    @reg.register()
    class PDMNeck:
        pass

    with pytest.raises(KeyError) as err:
        reg.get('PDMNek')
    msg = str(err.value)
    assert "did you mean 'PDMNeck'" in msg and "available: ['PDMNeck']" in msg and 'NECKS' in msg
    with pytest.raises(KeyError, match='no .NAME. key'):
        reg.build({'X': 1})


def test_registry_rejects_duplicate_names():
    reg = Registry('R')

    @reg.register('a')
    class A:
        pass

    with pytest.raises(KeyError, match='already registered'):
        @reg.register('a')
        class B:
            pass


# ------------------------------------------------------------------------------------------ keys
KEYS = {
    'SIZE': Key(5, 'structuring element size'),
    'SCALE': Key(0.4, 'cell size in metres'),
    'MODE': Key('joint', 'mode', choices=['joint', 'auxiliary']),
    'FLAG': Key(False, 'a switch'),
    'WIDTHS': Key([64, 64], 'layer widths'),
    'NEEDED': Key(REQUIRED, 'must be given'),
    'SUB': Key(schema={'A': Key(1, 'a'), 'B': Key('x', 'b')}, doc='nested'),
    'LAYERS': Key([], 'list of layers', each={'NPOINT': Key(REQUIRED, 'points'), 'R': Key(0.8, 'radius')}),
}


def test_resolve_fills_defaults_recursively():
    out = C.resolve_keys({'NEEDED': 1, 'SUB': {'B': 'y'}, 'LAYERS': [{'NPOINT': 4}]}, KEYS, 'M')
    assert out.SIZE == 5 and out.MODE == 'joint' and out.WIDTHS == [64, 64]
    assert out.SUB == {'A': 1, 'B': 'y'} and out.LAYERS == [{'NPOINT': 4, 'R': 0.8}]
    out.WIDTHS.append(1)                      # defaults are copied, not shared
    assert KEYS['WIDTHS'].default == [64, 64]


def test_unknown_key_names_it_and_allowed_keys():
    with pytest.raises(ConfigError) as err:
        C.resolve_keys({'NEEDED': 1, 'SIZ': 3}, KEYS, 'MODEL.NECK')
    msg = str(err.value)
    assert "MODEL.NECK: unknown key 'SIZ'" in msg and "did you mean 'SIZE'" in msg and "'SCALE'" in msg
    with pytest.raises(ConfigError, match=r"MODEL.NECK.SUB: unknown key 'C'"):
        C.resolve_keys({'NEEDED': 1, 'SUB': {'C': 1}}, KEYS, 'MODEL.NECK')
    with pytest.raises(ConfigError, match=r"MODEL.NECK.LAYERS\[1\]: unknown key 'NPOINTS'"):
        C.resolve_keys({'NEEDED': 1, 'LAYERS': [{'NPOINT': 1}, {'NPOINTS': 2}]}, KEYS, 'MODEL.NECK')


@pytest.mark.parametrize('cfg, match', [
    ({}, r'M.NEEDED is required: must be given'),
    ({'NEEDED': 1, 'SIZE': 2.5}, r'M.SIZE: expected int, got float'),
    ({'NEEDED': 1, 'SIZE': True}, r'M.SIZE: expected int, got bool'),
    ({'NEEDED': 1, 'FLAG': 1}, r'M.FLAG: expected bool'),
    ({'NEEDED': 1, 'MODE': 'jiont'}, r"M.MODE: 'jiont' is not one of \['joint', 'auxiliary'\] \(did you mean 'joint'"),
    ({'NEEDED': 1, 'WIDTHS': 3}, r'M.WIDTHS: expected list/tuple'),
    ({'NEEDED': 1, 'LAYERS': [{}]}, r'M.LAYERS\[0\].NPOINT is required'),
    ('notamapping', r'M: expected a mapping'),
])
def test_resolve_errors(cfg, match):
    with pytest.raises(ConfigError, match=match):
        C.resolve_keys(cfg, KEYS, 'M')


def test_float_key_accepts_int():
    assert C.resolve_keys({'NEEDED': 1, 'SCALE': 1}, KEYS, 'M').SCALE == 1


# ------------------------------------------------------------------------------------------ files
def test_base_config_relative_to_including_file(tmp_path, monkeypatch):
    _write(tmp_path / 'cfgs' / 'dataset_configs' / 'ds.yaml',
           {'DATASET': 'X', 'PATH': 'base', 'LIST': [1, 2, 3], 'NESTED': {'A': 1, 'B': 2}})
    model = _write(tmp_path / 'cfgs' / 'kitti_models' / 'm.yaml',
                   {'DATA_CONFIG': {'_BASE_CONFIG_': '../dataset_configs/ds.yaml', 'LIST': [9],
                                    'NESTED': {'B': 3}},
                    'OTHER': 1})
    elsewhere = tmp_path / 'somewhere_else'
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)              # the working directory must not matter
    cfg = C.load_yaml(model)
    assert cfg['DATA_CONFIG'] == {'DATASET': 'X', 'PATH': 'base', 'LIST': [9], 'NESTED': {'A': 1, 'B': 3}}


def test_base_config_openpcdet_style_repo_relative_path(tmp_path):
    _write(tmp_path / 'cfgs' / 'dataset_configs' / 'ds.yaml', {'DATASET': 'X'})
    model = _write(tmp_path / 'cfgs' / 'kitti_models' / 'm.yaml',
                   {'DATA_CONFIG': {'_BASE_CONFIG_': 'cfgs/dataset_configs/ds.yaml'}})
    assert C.load_yaml(model)['DATA_CONFIG'] == {'DATASET': 'X'}


def test_base_config_chain_and_errors(tmp_path):
    _write(tmp_path / 'a.yaml', {'V': 1, 'W': 1})
    _write(tmp_path / 'b.yaml', {'_BASE_CONFIG_': 'a.yaml', 'W': 2})
    c = _write(tmp_path / 'c.yaml', {'_BASE_CONFIG_': 'b.yaml', 'X': 3})
    assert C.load_yaml(c) == {'V': 1, 'W': 2, 'X': 3}
    missing = _write(tmp_path / 'd.yaml', {'_BASE_CONFIG_': 'nope.yaml'})
    with pytest.raises(ConfigError, match="d.yaml: _BASE_CONFIG_ 'nope.yaml' not found"):
        C.load_yaml(missing)
    _write(tmp_path / 'e.yaml', {'_BASE_CONFIG_': 'f.yaml'})
    f = _write(tmp_path / 'f.yaml', {'_BASE_CONFIG_': 'e.yaml'})
    with pytest.raises(ConfigError, match='cycle'):
        C.load_yaml(f)
    with pytest.raises(ConfigError, match='config file not found'):
        C.load_yaml(tmp_path / 'absent.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('A: [1, 2\n')
    with pytest.raises(ConfigError, match='invalid YAML'):
        C.load_yaml(bad)


# ------------------------------------------------------------------------------------------ --set
def _cfg():
    return C.resolve_keys({'NEEDED': 1}, KEYS, 'M')


def test_set_list_types():
    cfg = _cfg()
    C.apply_set_list(cfg, ['SIZE', '7', 'SCALE', '1e-3', 'MODE', 'auxiliary', 'FLAG', 'true',
                           'WIDTHS', '[32, 16]', 'SUB.B=z', 'SUB.A', '2.0'])
    assert cfg.SIZE == 7 and cfg.SCALE == pytest.approx(1e-3) and isinstance(cfg.SCALE, float)
    assert cfg.MODE == 'auxiliary' and cfg.FLAG is True and cfg.WIDTHS == [32, 16]
    assert cfg.SUB.B == 'z' and cfg.SUB.A == 2 and isinstance(cfg.SUB.A, int)


@pytest.mark.parametrize('pair, match', [
    (['SIZE', '2.5'], r'--set SIZE: expected an integer'),
    (['FLAG', '1'], r'--set FLAG: expected true/false'),
    (['SCALE', 'abc'], r'--set SCALE: expected a number'),
    (['WIDTHS', '[a, b]'], r'--set WIDTHS: expected a list of numbers'),
    (['WIDTHS', '5'], r'--set WIDTHS: expected a list'),
    (['SUB', '3'], r'--set SUB: expected a mapping'),
    (['SUB.Q', '1'], r"--set SUB.Q: unknown key 'Q' under SUB"),
    (['SIZEE', '1'], r"--set SIZEE: unknown key 'SIZEE' under the root \(did you mean 'SIZE'"),
    (['LAYERS.0', '1'], r'--set LAYERS.0: LAYERS is a list of 0'),
    (['SIZE'], r'--set SIZE: missing value'),
])
def test_set_list_errors(pair, match):
    with pytest.raises(ConfigError, match=match):
        C.apply_set_list(_cfg(), pair)


def test_set_list_into_list_of_mappings():
    cfg = C.resolve_keys({'NEEDED': 1, 'LAYERS': [{'NPOINT': 4}, {'NPOINT': 8}]}, KEYS, 'M')
    C.apply_set_list(cfg, ['LAYERS.1.R', '1.6', 'LAYERS.-1.NPOINT', '16'])
    assert cfg.LAYERS[1] == {'NPOINT': 16, 'R': 1.6}


def test_save_config_roundtrip(tmp_path):
    cfg = _cfg()
    path = C.save_config(cfg, tmp_path / 'run' / 'cfg.yaml')
    with open(path) as f:
        assert yaml.safe_load(f) == C.to_plain(cfg)
    assert not [p for p in os.listdir(tmp_path / 'run') if p.endswith('.tmp')]


def test_keys_reference_lists_nested_keys():
    lines = '\n'.join(C.keys_reference(KEYS))
    assert '`SUB.A`' in lines and '`LAYERS[].NPOINT`' in lines and 'REQUIRED' in lines


# ------------------------------------------------------------------------------------------ declared bounds
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CPU_CFG = os.path.join(REPO, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml')


@pytest.mark.parametrize('pair, match', [
    (['MODEL.POST_PROCESSING.SCORE_THRESH', 'nan'], r'cfg\.MODEL\.POST_PROCESSING\.SCORE_THRESH: nan is not a valid'),
    (['MODEL.POST_PROCESSING.SCORE_THRESH', '1.5'], r'SCORE_THRESH: 1\.5 is outside \[0, 1\]'),
    (['MODEL.POST_PROCESSING.SCORE_THRESH', '-0.1'], r'SCORE_THRESH: -0\.1 is outside \[0, 1\]'),
    (['MODEL.POST_PROCESSING.NMS_CONFIG.NMS_THRESH', '2'], r'NMS_CONFIG\.NMS_THRESH: 2\.0 is outside \[0, 1\]'),
    (['MODEL.POST_PROCESSING.RECALL_THRESH_LIST', '[0.3, 7]'], r'RECALL_THRESH_LIST\[1\]: 7 is outside \[0, 1\]'),
    (['OPTIMIZATION.GRAD_ACCUMULATION', '-3'], r'cfg\.OPTIMIZATION\.GRAD_ACCUMULATION: -3 is outside \[1, inf\)'),
    (['OPTIMIZATION.MOMS', '[0.95]'], r'cfg\.OPTIMIZATION\.MOMS: expected 2 values, got 1: \[0\.95\]'),
    (['OPTIMIZATION.MOMS', '[0.95, 1.0]'], r'OPTIMIZATION\.MOMS\[1\]: 1\.0 is outside \[0, 1\)'),
    (['OPTIMIZATION.PCT_START', '1.5'], r'OPTIMIZATION\.PCT_START: 1\.5 is outside \[0, 1\]'),
    (['OPTIMIZATION.WEIGHT_DECAY', '-0.5'], r'OPTIMIZATION\.WEIGHT_DECAY: -0\.5 is outside \[0, inf\)'),
    (['OPTIMIZATION.LR', 'nan'], r'OPTIMIZATION\.LR: nan is not a valid'),
    (['OPTIMIZATION.BATCH_SIZE_PER_GPU', '0'], r'BATCH_SIZE_PER_GPU: 0 is outside \[1, inf\)'),
    (['OPTIMIZATION.DIV_FACTOR', '0'], r'DIV_FACTOR: 0 is outside \(0, inf\)'),
])
def test_declared_bounds_refuse_nan_and_out_of_range_values(pair, match):
    with pytest.raises(ConfigError, match=match):
        C.load_config(CPU_CFG, pair)


def test_bounds_edges_and_nan_everywhere():
    keys = {'P': Key(0.5, 'a probability', bounds='[0, 1)'), 'L': Key([1.0, 2.0], 'sizes', bounds='(0, inf)'),
            'FREE': Key(0.1, 'no bounds'), 'NESTED': Key([[1.0]], 'no bounds either'),
            'CLIP': Key(10, 'null = off', types=(int, float), bounds='[0, inf)')}
    assert C.resolve_keys({'P': 0, 'L': [1e-9, 1e9], 'CLIP': None}, keys).P == 0
    for cfg, match in [({'P': 1.0}, r'P: 1\.0 is outside \[0, 1\)'), ({'L': [0.0]}, r'L\[0\]: 0\.0 is outside'),
                       ({'L': ['a']}, r"L\[0\]: expected a number in \(0, inf\), got str 'a'"),
                       ({'FREE': float('nan')}, 'FREE: nan is not a valid value'),
                       ({'NESTED': [[1.0, float('nan')]]}, r'NESTED\[0\]\[1\]: nan')]:
        with pytest.raises(ConfigError, match=match):
            C.resolve_keys(cfg, keys)
    with pytest.raises(ValueError, match="write an interval such as"):
        Key(0.5, 'x', bounds='0..1')
    assert "Range: [0, 1)." in '\n'.join(C.keys_reference(keys))


def test_every_threshold_probability_and_fraction_key_declares_its_bounds():
    """A key whose name says it is a threshold, probability, overlap, fraction or momentum is checked against an
    interval (a NaN or out-of-range value would give 0 detections / a broken schedule without a word)."""
    import re
    from pdmssd.registry import REGISTRIES
    tables = [('cfg', C.root_sections(shipped_only=True))]
    tables += [(name, cls.CONFIG_KEYS) for reg in REGISTRIES.values() for name in reg.keys()
               for cls in [reg.get(name)] if cls.__module__.startswith('pdmssd.')]
    unbounded = []
    while tables:
        where, keys = tables.pop()
        for k, key in keys.items():
            tables += [(f'{where}.{k}', sub) for sub in (key.schema, key.each) if sub]
            if re.search(r'THRESH|PROBABILITY|OVERLAP|PCT|MOMS|MOMENTUM|GRAD_ACCUMULATION|WEIGHT_DECAY', k) \
                    and key.bounds is None:
                unbounded.append(f'{where}.{k}')
    assert unbounded == []
