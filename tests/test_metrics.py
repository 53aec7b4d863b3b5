"""Hand-computed cases for the AlpaSim metrics (paper Eq. 3), ADE, jerk W1 and the reports."""
import json
import math
import os
import stat

import numpy as np
import pytest

from opted_common.json_io import read_json, write_json
from opted_sim.metrics import (
    CollisionKind, EpisodeBatch, MetricsConfig, ade, aggregate, aggregate_over_seeds, body_jerk,
    evaluate_scenes, jerk_wasserstein, km_per_infraction, latency_summary, markdown_table,
    project_onto_route)

# A straight 100 m logged route along +x, one vertex per metre.
ROUTE_100M = np.stack([np.arange(101.0), np.zeros(101)], axis=1)


def episode(ego_x, ego_y=None, collision=None, offroad=None, route=ROUTE_100M, warmup_steps=0):
    """A one-episode batch: the ego at (ego_x[t], ego_y[t]); events as {step: value}."""
    ego_x = np.asarray(ego_x, np.float64)
    steps = len(ego_x)
    ego_y = np.zeros(steps) if ego_y is None else np.asarray(ego_y, np.float64)
    collisions = np.zeros(steps, np.int8)
    for step, kind in (collision or {}).items():
        collisions[step] = kind
    offroads = np.zeros(steps, bool)
    offroads[list(offroad or [])] = True
    return EpisodeBatch(
        ego_xy=np.stack([ego_x, ego_y], axis=1)[None], ego_yaw=np.zeros((1, steps)),
        alive=np.ones((1, steps), bool), collision=collisions[None], offroad=offroads[None],
        log_xy=route[None], log_valid=np.ones((1, len(route)), bool), warmup_steps=warmup_steps)


def evaluate_one(batch):
    results = evaluate_scenes(batch)
    return {name: getattr(results, name)[0] for name in (
        'progress', 'score', 'failed', 'collision_at_fault', 'collision_rear', 'offroad',
        'corridor_exit', 'infraction', 'distance_m', 'log_length_m', 'cut_step')}


def test_half_the_route_scores_progress_over_saturation():
    result = evaluate_one(episode(np.arange(51.0)))
    assert result['progress'] == pytest.approx(0.5)
    assert result['score'] == pytest.approx(0.5 / 0.8)  # 0.625
    assert result['distance_m'] == pytest.approx(50.0)
    assert not result['failed'] and result['cut_step'] == 50


def test_progress_saturates_at_80_percent():
    result = evaluate_one(episode(np.arange(86.0)))
    assert result['progress'] == pytest.approx(0.85)
    assert result['score'] == 1.0


def test_corridor_exit_at_4_m_cuts_and_fails_and_keeps_the_cut_step():
    x = np.arange(21.0)
    inside = evaluate_one(episode(x, ego_y=np.where(x >= 10, 3.9, 0.0)))
    assert not inside['failed'] and not inside['corridor_exit']
    assert inside['cut_step'] == 20 and inside['score'] == pytest.approx(0.2 / 0.8)

    outside = evaluate_one(episode(x, ego_y=np.where(x >= 10, 4.0, 0.0)))
    assert outside['failed'] and outside['corridor_exit'] and not outside['infraction']
    assert outside['score'] == 0.0
    assert outside['cut_step'] == 10
    assert outside['progress'] == pytest.approx(0.10)  # the cut step's projection, x = 10
    # Distance stops at the cut: 9 m along the axis, then the jump to (10, 4).
    assert outside['distance_m'] == pytest.approx(9.0 + math.sqrt(17.0))

    # The WOMD evaluation (paper Table III) has no corridor condition.
    far = episode(x, ego_y=np.where(x >= 10, 40.0, 0.0))
    unbounded = evaluate_scenes(far, MetricsConfig(corridor_m=math.inf))
    assert not unbounded.failed[0] and unbounded.cut_step[0] == 20


def test_driving_past_the_end_of_the_log_cuts_without_failing():
    # 4 m beyond the end is 4 m from the polyline (cut) but 0 m from it laterally (no failure).
    result = evaluate_one(episode(np.arange(90.0, 111.0)))
    assert result['cut_step'] == 14 and not result['failed']
    assert result['progress'] == 1.0 and result['score'] == 1.0


def test_rear_collision_cuts_without_failing_or_counting_as_infraction():
    result = evaluate_one(episode(np.arange(21.0), collision={5: CollisionKind.REAR}))
    assert result['collision_rear'] and not result['collision_at_fault']
    assert not result['failed'] and not result['infraction']
    assert result['cut_step'] == 5 and result['distance_m'] == pytest.approx(5.0)
    assert result['score'] == pytest.approx(0.05 / 0.8)


@pytest.mark.parametrize('kind', [CollisionKind.FRONT, CollisionKind.LATERAL])
def test_front_and_lateral_collisions_fail_and_are_infractions(kind):
    result = evaluate_one(episode(np.arange(91.0), collision={85: kind}))
    assert result['collision_at_fault'] and result['failed'] and result['infraction']
    assert result['score'] == 0.0 and result['cut_step'] == 85
    assert result['progress'] == pytest.approx(0.85)


def test_offroad_fails_and_is_an_infraction():
    result = evaluate_one(episode(np.arange(21.0), offroad=[7, 8, 9]))
    assert result['offroad'] and result['failed'] and result['infraction']
    assert result['score'] == 0.0 and result['cut_step'] == 7


def test_events_during_the_warm_up_are_ignored():
    batch = episode(np.arange(21.0), collision={2: CollisionKind.FRONT}, offroad=[4],
                    warmup_steps=5)
    result = evaluate_one(batch)
    assert not result['failed'] and not result['infraction']
    assert result['cut_step'] == 20
    assert result['distance_m'] == pytest.approx(15.0)  # from step 5 to step 20
    assert result['score'] == pytest.approx(0.2 / 0.8)


def test_a_logged_path_shorter_than_5_m_scores_1_unless_it_fails():
    short = np.stack([np.arange(4.0), np.zeros(4)], axis=1)  # 3 m
    standing = evaluate_one(episode(np.zeros(10), route=short))
    assert standing['progress'] == 0.0 and standing['score'] == 1.0
    # AlpaSim overrides only the progress score; hard failures still zero the scene.
    crashed = evaluate_one(episode(np.zeros(10), route=short, collision={3: CollisionKind.FRONT}))
    assert crashed['score'] == 0.0


def test_km_per_infraction():
    assert km_per_infraction(np.array([1000.0, 2000.0]), np.array([False, False])) == math.inf
    kilometre = np.linspace(0.0, 1000.0, 101)
    route = np.stack([kilometre, np.zeros(101)], axis=1)
    scenes = [episode(kilometre, collision={100: CollisionKind.FRONT}, route=route),
              episode(kilometre, offroad=[100], route=route),
              episode(kilometre, collision={100: CollisionKind.REAR}, route=route)]
    batch = EpisodeBatch(*(np.concatenate([getattr(s, f) for s in scenes]) for f in (
        'ego_xy', 'ego_yaw', 'alive', 'collision', 'offroad', 'log_xy', 'log_valid')),
        warmup_steps=0)
    report = aggregate(evaluate_scenes(batch))
    assert report['distance_km'] == pytest.approx(3.0) and report['infractions'] == 2
    assert report['km_per_infraction'] == pytest.approx(1.5)
    assert report['collision_at_fault_rate'] == pytest.approx(1 / 3)
    assert report['offroad_rate'] == pytest.approx(1 / 3)
    assert report['collision_rear_rate'] == pytest.approx(1 / 3)
    assert report['scene_score'] == pytest.approx(1 / 3)


def test_episodes_of_different_lengths_are_evaluated_independently():
    # The batch result for each episode equals its result evaluated alone.
    cases = [episode(np.arange(51.0)), episode(np.arange(21.0), collision={5: CollisionKind.REAR}),
             episode(np.arange(21.0), ego_y=np.where(np.arange(21) >= 10, 4.0, 0.0))]
    steps = 51
    pad = [steps - c.num_steps for c in cases]
    batch = EpisodeBatch(
        ego_xy=np.concatenate([np.pad(c.ego_xy, ((0, 0), (0, p), (0, 0)), constant_values=77.0)
                               for c, p in zip(cases, pad)]),
        ego_yaw=np.zeros((3, steps)),
        alive=np.concatenate([np.pad(c.alive, ((0, 0), (0, p))) for c, p in zip(cases, pad)]),
        collision=np.concatenate([np.pad(c.collision, ((0, 0), (0, p)),
                                         constant_values=CollisionKind.FRONT)
                                  for c, p in zip(cases, pad)]),
        offroad=np.concatenate([np.pad(c.offroad, ((0, 0), (0, p)), constant_values=True)
                                for c, p in zip(cases, pad)]),
        log_xy=np.repeat(ROUTE_100M[None], 3, axis=0), log_valid=np.ones((3, 101), bool),
        warmup_steps=0)
    together = evaluate_scenes(batch)
    for index, case in enumerate(cases):
        alone = evaluate_scenes(case)
        for name in ('progress', 'score', 'failed', 'distance_m', 'cut_step'):
            assert getattr(together, name)[index] == pytest.approx(getattr(alone, name)[0]), name


def test_projection_onto_a_bent_route_and_past_its_end():
    route = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [10.0, 10.0]])  # last: standing
    valid = np.array([True, True, True, True])
    # An invalid logged step in the middle is skipped, not joined to (999, 999).
    route_with_gap = np.insert(route, 1, [[999.0, 999.0]], axis=0)
    valid_with_gap = np.insert(valid, 1, False)
    points = np.array([[[12.0, 5.0], [10.0, 14.0], [13.0, 14.0], [-3.0, 0.0]]])
    for log_xy, log_valid in ((route, valid), (route_with_gap, valid_with_gap)):
        projection = project_onto_route(points, log_xy[None], log_valid[None])
        np.testing.assert_allclose(projection.length_m, [20.0])
        np.testing.assert_allclose(projection.arc_m[0], [15.0, 20.0, 20.0, 0.0])
        np.testing.assert_allclose(projection.distance_m[0], [2.0, 4.0, 5.0, 3.0])
        # Past the end only the offset across the final heading (+y) counts.
        np.testing.assert_allclose(projection.lateral_m[0], [2.0, 0.0, 3.0, 3.0])
        np.testing.assert_allclose(projection.progress[0], [0.75, 1.0, 1.0, 0.0])


def test_batch_rejects_inconsistent_input():
    good = episode(np.arange(5.0))
    fields = {f: getattr(good, f) for f in ('ego_xy', 'ego_yaw', 'alive', 'collision', 'offroad',
                                            'log_xy', 'log_valid')}
    with pytest.raises(ValueError, match='prefix'):
        EpisodeBatch(**{**fields, 'alive': np.array([[True, False, True, True, True]])},
                     warmup_steps=0)
    with pytest.raises(ValueError, match='ego_yaw'):
        EpisodeBatch(**{**fields, 'ego_yaw': np.zeros((1, 4))}, warmup_steps=0)
    with pytest.raises(ValueError, match='warm-up'):
        EpisodeBatch(**{**fields, 'alive': np.array([[True, True, False, False, False]])},
                     warmup_steps=3)
    with pytest.raises(ValueError, match='CollisionKind'):
        EpisodeBatch(**{**fields, 'collision': np.full((1, 5), 7)}, warmup_steps=0)


def test_ade_interpolates_the_log_and_stops_at_3_s():
    # Log at 10 m/s along x: entry k is at (k, 0) m, time k * 0.1 s.
    frames = 51
    log = np.stack([np.arange(frames, dtype=float), np.zeros(frames)], axis=1)
    times = np.array([0.25, 1.0, 3.0, 3.5])
    # Errors 3 m (against the interpolated (2.5, 0)), 4 m and 5 m; the 3.5 s waypoint is ignored.
    plan = np.array([[2.5, 3.0], [14.0, 0.0], [30.0, 5.0], [500.0, 500.0]])
    valid = np.ones((3, frames), bool)
    valid[1, 20:] = False   # the log ends after 1.9 s: only the first two waypoints compare
    valid[2] = False        # nothing to compare
    result = ade(np.repeat(plan[None], 3, axis=0), times, np.repeat(log[None], 3, axis=0), valid)
    np.testing.assert_allclose(result[:2], [4.0, 3.5])
    assert np.isnan(result[2])
    # A rigid transform of both plan and log leaves the value unchanged.
    c, s = np.cos(0.7), np.sin(0.7)
    rotation = np.array([[c, -s], [s, c]])
    moved = ade((plan @ rotation.T + 5.0)[None], times, (log @ rotation.T + 5.0)[None],
                valid[:1])
    np.testing.assert_allclose(moved, [4.0])


def _line(speed, jerk, heading=0.0, steps=40, dt=0.1):
    """Straight motion along `heading` with x(t) = speed t + jerk t^3 / 6."""
    t = np.arange(steps) * dt
    s = speed * t + jerk * t**3 / 6.0
    xy = np.stack([s * np.cos(heading), s * np.sin(heading)], axis=1)
    return xy[None], np.full((1, steps), heading), np.ones((1, steps), bool)


def test_constant_longitudinal_jerk_against_constant_speed():
    jerk = 2.0
    for heading in (0.0, 0.7):
        lon, lat, valid = body_jerk(*_line(10.0, jerk, heading), dt=0.1)
        assert lon.shape == (1, 37) and valid.all()
        np.testing.assert_allclose(lon, jerk, atol=1e-6)
        np.testing.assert_allclose(lat, 0.0, atol=1e-6)
        distances = jerk_wasserstein(*_line(10.0, jerk, heading), *_line(8.0, 0.0, heading))
        assert distances['jerk_w1_lon_mps3'] == pytest.approx(jerk, abs=1e-6)
        assert distances['jerk_w1_lat_mps3'] == pytest.approx(0.0, abs=1e-6)


def test_a_steady_turn_has_no_jerk_and_invalid_steps_drop_out():
    dt, radius, rate = 0.1, 20.0, 0.5   # 10 m/s on a 20 m circle
    angle = rate * np.arange(30) * dt
    xy = np.stack([radius * np.sin(angle), radius * (1.0 - np.cos(angle))], axis=1)[None]
    valid = np.ones((1, 30), bool)
    valid[0, 10] = False
    lon, lat, jerk_valid = body_jerk(xy, angle[None], valid, dt)
    np.testing.assert_allclose(lon, 0.0, atol=1e-6)
    np.testing.assert_allclose(lat, 0.0, atol=1e-6)
    # Samples 7..10 use step 10 (each sample i needs steps i..i+3).
    assert np.flatnonzero(~jerk_valid[0]).tolist() == [7, 8, 9, 10]


def test_aggregate_over_seeds_mean_and_sample_std():
    seeds = [{'scene_score': 0.4, 'km_per_infraction': 1.0},
             {'scene_score': 0.6, 'km_per_infraction': 2.0}]
    summary = aggregate_over_seeds(seeds)
    assert summary['scene_score']['mean'] == pytest.approx(0.5)
    assert summary['scene_score']['std'] == pytest.approx(math.sqrt(0.02))  # ddof = 1
    assert summary['km_per_infraction']['mean'] == pytest.approx(1.5)
    with_inf = aggregate_over_seeds([{'km_per_infraction': math.inf}, {'km_per_infraction': 2.0}])
    assert with_inf['km_per_infraction']['mean'] == math.inf
    assert math.isnan(with_inf['km_per_infraction']['std'])
    with pytest.raises(ValueError, match='seed 1'):
        aggregate_over_seeds([{'a': 1.0}, {'b': 1.0}])


def test_markdown_table_has_mean_plus_minus_std_cells():
    opted = aggregate_over_seeds([{'scene_score': 0.41, 'km_per_infraction': 0.42},
                                  {'scene_score': 0.43, 'km_per_infraction': 0.44}])
    base = aggregate_over_seeds([{'scene_score': 0.265, 'km_per_infraction': math.inf}])
    table = markdown_table({'LTFv6 Base': base, '+ OPTED': opted})
    lines = table.splitlines()
    assert lines[0] == '| Method | Scene score (%) ↑ | km/infr. ↑ |'
    assert lines[2] == '| LTFv6 Base | 26.5 | inf |'
    assert lines[3] == '| + OPTED | 42.0 ± 1.4 | 0.43 ± 0.01 |'


def test_json_is_atomic_and_keeps_infinity(tmp_path):
    results = evaluate_scenes(episode(np.arange(51.0)))
    report = aggregate(results)
    assert report['km_per_infraction'] == math.inf
    path = tmp_path / 'eval' / 'seed0.json'
    write_json(path, {'aggregate': report, 'scenes': results})
    text = path.read_text()
    assert '"km_per_infraction": "inf"' in text
    json.loads(text)   # strict JSON: no Infinity / NaN tokens
    assert [p.name for p in path.parent.iterdir()] == ['seed0.json']  # no temporary left
    loaded = read_json(path)
    assert loaded['aggregate'] == report
    assert loaded['scenes']['score'] == [pytest.approx(0.625)]
    assert loaded['scenes']['cut_step'] == [50]


def test_atomic_writes_get_a_normal_file_mode_and_keep_a_replaced_one(tmp_path):
    from opted_common.atomic import write_text_atomic
    old = os.umask(0o027)
    try:
        fresh = tmp_path / 'fresh.md'
        write_text_atomic(fresh, 'a')
        assert stat.S_IMODE(fresh.stat().st_mode) == 0o640     # 0o666 less the umask
        kept = tmp_path / 'kept.md'
        kept.write_text('old')
        kept.chmod(0o600)
        write_text_atomic(kept, 'new')
        assert stat.S_IMODE(kept.stat().st_mode) == 0o600 and kept.read_text() == 'new'
    finally:
        os.umask(old)


def test_latency_summary_in_milliseconds():
    summary = latency_summary(np.arange(1, 101) / 1000.0)   # 1 .. 100 ms
    assert summary['latency_median_ms'] == pytest.approx(50.5)
    assert summary['latency_p95_ms'] == pytest.approx(95.05)


def test_config_rejects_nonsense():
    with pytest.raises(ValueError, match='progress_saturation'):
        MetricsConfig(progress_saturation=0.0)


def test_jerk_smoothing_suppresses_position_noise_but_keeps_cubic_motion():
    t = np.arange(91) * 0.1
    clean = np.stack([10.0 * t, np.zeros_like(t)], -1)[None]
    noisy = clean + np.random.default_rng(0).normal(0.0, 0.01, clean.shape)   # 1 cm
    yaw, valid = np.zeros((1, 91)), np.ones((1, 91), bool)
    raw = MetricsConfig(jerk_smoothing_steps=1)
    smooth = MetricsConfig()
    w_raw = jerk_wasserstein(noisy, yaw, valid, clean, yaw, valid, raw)['jerk_w1_lon_mps3']
    w_smooth = jerk_wasserstein(noisy, yaw, valid, clean, yaw, valid, smooth)['jerk_w1_lon_mps3']
    assert w_raw > 10.0 and w_smooth < 0.2 * w_raw
    cubic = np.stack([t ** 3 / 3.0, np.zeros_like(t)], -1)[None]      # jerk exactly 2 m/s^3
    lon, _, ok = body_jerk(cubic, yaw, valid, 0.1, smooth.jerk_smoothing_steps)
    np.testing.assert_allclose(lon[ok], 2.0, atol=1e-6)
    with pytest.raises(ValueError, match='jerk_smoothing_steps'):
        MetricsConfig(jerk_smoothing_steps=4)


def test_scene_rows_name_the_failure_and_compare_speeds_with_the_log(tmp_path):
    from opted_sim.metrics import scene_rows, write_scene_csv
    slow = episode(np.arange(51.0) * 0.5)            # half the log's 1 m/step pace, no failure
    hit = episode(np.arange(51.0), collision={20: CollisionKind.FRONT}, offroad=[30])
    batches = [slow, hit]
    rows = [scene_rows(b, evaluate_scenes(b), [name])[0] for b, name in zip(batches, 'ab')]
    # 25 m in 5 s (5 m/s) against the log's 50 m in the same window (10 m/s)
    assert rows[0]['outcome'] == 'slow' and rows[0]['cut_step'] == 50
    assert rows[0]['mean_speed_mps'] == pytest.approx(5.0) and \
        rows[0]['log_mean_speed_mps'] == pytest.approx(10.0)
    assert rows[0]['score'] == pytest.approx(0.25 / 0.8)
    # the window ends at the collision (step 20): collision, not the later off-road
    assert rows[1]['outcome'] == 'collision' and rows[1]['cut_step'] == 20 and rows[1]['score'] == 0
    assert rows[1]['mean_speed_mps'] == pytest.approx(10.0)
    done = scene_rows(episode(np.arange(91.0)), evaluate_scenes(episode(np.arange(91.0))), ['c'])
    assert done[0]['outcome'] == 'ok'
    with pytest.raises(ValueError, match='2 scene ids for 1 episodes'):
        scene_rows(slow, evaluate_scenes(slow), ['a', 'b'])
    write_scene_csv(tmp_path / 's.csv', rows)
    lines = (tmp_path / 's.csv').read_text().splitlines()
    assert lines[0].startswith('scene,score,outcome') and lines[1].startswith('a,0.3125,slow,50')


def test_evaluate_writes_its_tables_under_a_name_with_a_dot(tmp_path, capsys):
    from opted_trainer.evaluate import main
    out = tmp_path / 'teacher-hr-0.1-gen'
    assert main(['--policy', 'log', '--scenes', 'gen:target:2:5', '--out', str(out),
                 '--per-scene']) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ['teacher-hr-0.1-gen-scenes.csv', 'teacher-hr-0.1-gen.json',
                     'teacher-hr-0.1-gen.md'], names
    import json
    assert json.loads((tmp_path / 'teacher-hr-0.1-gen.json').read_text())['scenes'] == \
        'gen:target:2:5'


def test_evaluate_drops_the_corridor_condition_on_request(tmp_path, monkeypatch):
    """--corridor-m inf (the paper's WOMD figures) reaches the metrics the scenes are scored with
    (the default, 4 m, where it is not given) and is recorded with them."""
    from opted_trainer import evaluate
    scored_with = []
    real_evaluate = evaluate.evaluate
    monkeypatch.setattr(evaluate, 'evaluate', lambda driven, config: scored_with.append(
        config.corridor_m) or real_evaluate(driven, config))
    for name, extra in (('inf', ['--corridor-m', 'inf']), ('default', [])):
        assert evaluate.main(['--policy', 'log', '--scenes', 'gen:target:2:5', '--out',
                              str(tmp_path / name), *extra]) == 0
    assert scored_with == [float('inf'), MetricsConfig().corridor_m] and scored_with[1] == 4.0
    payload = read_json(tmp_path / 'inf.json')
    assert payload['corridor_m'] == float('inf') and payload['events'] == 'alpasim'
    assert read_json(tmp_path / 'default.json')['corridor_m'] == 4.0


def test_evaluate_with_pufferdrive_event_rules_records_them(tmp_path, monkeypatch):
    """--events pufferdrive (the paper's WOMD setting) drives with those rules and says so."""
    from opted_trainer import evaluate
    driven_with = []
    real_drive = evaluate.drive
    monkeypatch.setattr(evaluate, 'drive', lambda bank, policy, config: driven_with.append(
        config) or real_drive(bank, policy, config))
    assert evaluate.main(['--policy', 'log', '--scenes', 'gen:target:2:5', '--out',
                          str(tmp_path / 'pd'), '--events', 'pufferdrive']) == 0
    assert read_json(tmp_path / 'pd.json')['events'] == 'pufferdrive'
    assert [(c.agent_box_scale, c.offroad_rule) for c in driven_with] == [(0.7, 'edges')]
    main = evaluate.main
    with pytest.raises(SystemExit):
        main(['--policy', 'log', '--events', 'carla'])
