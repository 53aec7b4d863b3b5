"""The common library (opted_common): run folders, CSV logs, result JSON files."""
import math

from opted_common.json_io import read_json, write_json
from opted_common.logs import rewrite_log, write_log_row
from opted_common.run_folder import pin_settings


def test_pin_settings_keeps_older_runs_resumable_and_refuses_a_changed_setting(tmp_path, capsys):
    run = tmp_path / 'run'
    run.mkdir()
    (run / 'args.json').write_text('{"student": "vavam", "lr": 0.0005}')   # before ground_texture
    implied = {'ground_texture': 0.0}
    assert pin_settings(run, {'student': 'vavam', 'lr': 0.0005, 'ground_texture': 0.0}, 'p',
                        implied)
    assert not pin_settings(run, {'student': 'vavam', 'lr': 0.0005, 'ground_texture': 0.15}, 'p',
                            implied)
    assert 'ground_texture=0.0, not 0.15' in capsys.readouterr().err
    assert not pin_settings(run, {'student': 'vavam', 'lr': 0.001}, 'p', implied)


def test_result_json_keeps_infinities_and_numpy_values_and_writes_nan_as_null(tmp_path):
    import numpy as np
    path = tmp_path / 'r.json'
    write_json(path, {'km': math.inf, 'low': -math.inf, 'nan': math.nan,
                      'scores': np.array([0.5, 1.0]), 'n': np.int64(3)})
    assert path.read_text().count('"inf"') == 1 and '"-inf"' in path.read_text()
    assert read_json(path) == {'km': math.inf, 'low': -math.inf, 'nan': None,
                               'scores': [0.5, 1.0], 'n': 3}


def test_a_log_rewritten_keeps_its_header_and_only_the_rows_given(tmp_path):
    path = tmp_path / 'log.csv'
    for i in range(3):
        write_log_row(path, {'iteration': i, 'loss': 1.0 / (i + 1)})
    rewrite_log(path, [{'iteration': 0, 'loss': 1.0}], ['iteration', 'loss'])
    assert path.read_text().splitlines() == ['iteration,loss', '0,1.0']
