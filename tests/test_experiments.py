"""`opted experiment table3` end to end on tiny settings: every row of the vectorized study is
built, the rows that need no training match a direct evaluation, the fine-tuned rows really moved
the student, and a second invocation reads the finished rows back instead of training again."""
import json

import pytest
import torch

from helpers import torch_threads

SIM = {'sim_config': {'max_agents': 32, 'max_roads': 64}}


@pytest.fixture
def checkpoints(tmp_path):
    """A small attention teacher, a small LSTM teacher, a small action student and a small
    vectorized waypoint student (untrained)."""
    from opted_teacher.policy import TeacherConfig, build_teacher, save_teacher
    paths = {}
    for name, config, seed in (('attention', TeacherConfig(width=16, heads=2), 1),
                               ('lstm', TeacherConfig(kind='puffer', width=16, hidden=32), 2),
                               ('student', TeacherConfig(width=16, heads=2), 3)):
        torch.manual_seed(seed)
        model = build_teacher(config)
        with torch.no_grad():   # a state-dependent action (the head starts at zero)
            for p in model.parameters():
                p.add_(0.05 * torch.randn_like(p))
        paths[name] = tmp_path / f'{name}.pt'
        save_teacher(paths[name], model, {**SIM, 'role': 'action-student'} if name == 'student'
                     else SIM)
    from opted_student.vector_waypoint import (VectorWaypointConfig, VectorWaypointStudent,
                                               save_waypoint_student)
    torch.manual_seed(4)
    paths['waypoint'] = tmp_path / 'waypoint.pt'
    save_waypoint_student(paths['waypoint'], VectorWaypointStudent(VectorWaypointConfig(
        width=16, heads=2)), {'role': 'waypoint-student'})
    return paths


def _args(tmp_path, paths, **over):
    args = {'--teachers': f"attn={paths['attention']},lstm={paths['lstm']}",
            '--student': str(paths['student']), '--waypoint-student': str(paths['waypoint']),
            '--waypoint-opted-iterations': '1', '--scenes': 'gen:target:4:1',
            '--eval-scenes': 'gen:target:3:1000', '--opted-iterations': '2',
            '--rlft-iterations': '1', '--rlft-value-warmup': '0',
            '--results-dir': str(tmp_path / 'results'), '--runs-dir': str(tmp_path / 'runs'),
            **over}
    return [x for kv in args.items() for x in kv]


def test_table3_builds_every_row_and_resumes(tmp_path, checkpoints, capsys):
    from opted_sim.bank import BankConfig, pack_scenes
    from opted_sim.metrics import MetricsConfig
    from opted_sim.scenes.sources import load_scene_set
    from opted_sim.simulator import SimConfig
    from opted_teacher.policy import load_teacher
    from opted_trainer.experiments.table3 import table3
    from opted_trainer.experiments.vectorized import vector_metrics
    with torch_threads(1):
        assert table3(_args(tmp_path, checkpoints)) == 0
    record = json.loads((tmp_path / 'results' / 'table3.json').read_text())
    rows = record['rows']
    assert list(rows) == ['Teacher: attn', 'Teacher: lstm', 'Action student (BC)',
                          'Action student + RLFT', 'Action student + OPTED (attn)',
                          'Action student + OPTED (lstm)', 'Waypoint student (BC)',
                          'Waypoint student + OPTED (attn)']
    table = (tmp_path / 'results' / 'table3.md').read_text()
    for label in rows:
        assert f'| {label} |' in table
    assert 'without the corridor condition' in table

    # rows without training are the direct evaluation of their checkpoint (deterministic)
    bank = pack_scenes(load_scene_set('gen:target:3:1000'), BankConfig(cell_segments=64))
    sim = SimConfig(max_agents=32, max_roads=64)
    no_corridor = MetricsConfig(corridor_m=float('inf'))
    for label, key in (('Teacher: lstm', 'lstm'), ('Action student (BC)', 'student')):
        direct = vector_metrics(load_teacher(checkpoints[key])[0], bank, sim, no_corridor)
        got = rows[label][0]['gen:target:3:1000']
        for metric in ('scene_score', 'progress', 'jerk_w1_lon_mps3'):
            assert got[metric] == pytest.approx(direct[metric], abs=1e-9), (label, metric)

    # fine-tuned rows saved a student that moved away from the BC one, and recorded its training
    base = load_teacher(checkpoints['student'])[0].state_dict()
    for folder in ('rlft-s0', 'opted-attn-s0', 'opted-lstm-s0'):   # teacher-format students
        tuned, payload = load_teacher(tmp_path / 'runs' / folder / 'student.pt')
        moved = max((tuned.state_dict()[k].float() - v.float()).abs().max().item()
                    for k, v in base.items() if v.is_floating_point())
        assert moved > 1e-4, folder
        assert payload['role'] == 'action-student' and payload['sim_config'] == SIM['sim_config']
    opted = load_teacher(tmp_path / 'runs' / 'opted-attn-s0' / 'student.pt')[1]['fine_tuning']
    assert opted['episodes'] == 8 and len(opted['kl_last']) == 2     # 2 iterations of 4 scenes
    from opted_student.vector_waypoint import load_waypoint_student
    tuned, payload = load_waypoint_student(tmp_path / 'runs' / 'waypoint-opted-attn-s0' /
                                           'student.pt')
    assert payload['fine_tuning']['episodes'] == 4 and payload['role'] == 'waypoint-student'
    assert tuned.head.weight.abs().max() > 0       # the zero-initialised head was trained
    assert 'plans_rejected' in rows['Waypoint student + OPTED (attn)'][0]['gen:target:3:1000']

    # a second invocation trains nothing: the finished rows are read back unchanged
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / 'runs').rglob('*') if p.is_file()}
    with torch_threads(1):
        assert table3(_args(tmp_path, checkpoints)) == 0
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert json.loads((tmp_path / 'results' / 'table3.json').read_text())['rows'] == rows

    # a row made with other settings is refused by name, not silently reused
    with torch_threads(1):
        assert table3(_args(tmp_path, checkpoints, **{'--opted-iterations': '3'})) == 2
    assert 'opted_iterations=2, not 3' in capsys.readouterr().err


def test_table3_refuses_a_bad_teacher_list_by_name(tmp_path, checkpoints, capsys):
    from opted_trainer.experiments.table3 import table3
    assert table3(_args(tmp_path, checkpoints, **{'--teachers': 'attn'})) == 2
    assert "'attn' is not 'name=path'" in capsys.readouterr().err
    assert table3(_args(tmp_path, checkpoints, **{'--teachers': 'x=/nope/teacher.pt'})) == 2
    assert "teacher 'x': no file /nope/teacher.pt" in capsys.readouterr().err
    assert not (tmp_path / 'results').exists()


def test_the_vectorized_study_refuses_a_teacher_that_observes_route_tokens(tmp_path, capsys):
    """Its action students read the teacher's own observation, which for such a teacher holds
    route tokens they do not: table3 and sample-efficiency name the teacher and stop."""
    from opted_teacher.policy import TeacherConfig, build_teacher, save_teacher
    from opted_trainer import experiments
    routed = tmp_path / 'routed.pt'
    save_teacher(routed, build_teacher(TeacherConfig(width=16, heads=2)),
                 {'sim_config': {'max_agents': 32, 'max_roads': 64, 'route_tokens': 12}})
    assert experiments.main(['table3', '--teachers', f'routed={routed}', '--seeds', '1']) == 2
    assert f"teacher 'routed': {routed}: observes 12 route tokens" in capsys.readouterr().err
    assert experiments.main(['sample-efficiency', '--teacher', str(routed)]) == 2
    assert 'observes 12 route tokens' in capsys.readouterr().err


def test_experiment_commands_run_on_a_tiny_configuration_and_write_their_tables(tmp_path):
    """A smoke run of table1 (base only), sample-efficiency, teacher and controller on one or two
    generated scenes: each exits 0 and writes its table and JSON where --out says, with a row
    per method and finite scene scores in [0, 1]."""
    import json
    import math

    from opted_trainer import experiments
    student = 'checkpoints/student-vavam/student.pt'
    runs = {
        'table1': ['--students', 'ltf', '--methods', 'base', '--seeds', '1',
                   '--scenes', 'gen:target:1', '--eval-scenes', 'gen:target:1:500',
                   '--pretrain-scenes', 'gen:pretrain:1:1000'],
        'sample-efficiency': ['--scenes', 'gen:target:2', '--eval-scenes', 'gen:target:2:500',
                              '--opted-iterations', '1', '--opted-eval-every', '1',
                              '--opted-updates', '2', '--rlft-iterations', '1',
                              '--rlft-eval-every', '1'],
        'teacher': ['--scenes', 'gen:target:1:500'],
        'controller': ['--before', student, '--after', student, '--scenes', 'gen:target:1:500'],
    }
    expected_rows = {'table1': 1, 'sample-efficiency': None, 'teacher': 3, 'controller': 4}
    for name, args in runs.items():
        out = tmp_path / name
        assert experiments.main([name, *args, '--out', str(out)]) == 0, name
        assert out.with_name(name + '.md').is_file(), name
        payload = json.loads(out.with_name(name + '.json').read_text())
        if name == 'sample-efficiency':
            curves = [payload['opted'], payload['rlft']]
            assert all(len(c) >= 2 for c in curves)            # the start and one evaluation
            scores = [s for c in curves for _, s in c]
        else:
            rows = payload['rows']
            assert len(rows) == expected_rows[name], (name, list(rows))
            scores = [(r[0] if isinstance(r, list) else r)['scene_score'] for r in rows.values()]
        assert all(math.isfinite(s) and 0.0 <= s <= 1.0 for s in scores), (name, scores)
