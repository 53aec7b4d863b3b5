"""Table III: the vectorized study in the render-free simulator (teachers, the BC action student, +
RLFT, + OPTED with each teacher)."""
from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path

import torch

from opted_common import json_io
from opted_common.atomic import write_text_atomic
from opted_sim import metrics
from opted_sim.bank import pack_scenes
from opted_trainer.experiments.common import REPO, commit, slug
from opted_trainer.experiments.vectorized import (TABLE3_COLUMNS, TEACHERS, WAYPOINT_STUDENT,
                                                  action_opted, rlft_trainer, vector_metrics,
                                                  vector_opted_config, vector_study_teacher)


def table3(argv=None) -> int:
    p = argparse.ArgumentParser(prog='opted experiment table3',
                                description='Table III analogue (vectorized study): teachers, the '
                                            'BC action student, + RLFT and + OPTED with each '
                                            'teacher, in the render-free simulator')
    p.add_argument('--teachers', default=','.join(f'{k}={v}' for k, v in TEACHERS.items()),
                   help="comma-separated 'name=path' (teacher.pt files; names without commas)")
    p.add_argument('--student', default=str(REPO / 'checkpoints' / 'student-action' / 'student.pt'),
                   help='the BC action student')
    p.add_argument('--waypoint-student', default=str(WAYPOINT_STUDENT),
                   help="the BC vectorized waypoint student ('' leaves its rows out); it is "
                        'post-trained with the first teacher of --teachers, as in the paper')
    p.add_argument('--waypoint-opted-iterations', type=int, default=40, help='32 episodes each')
    p.add_argument('--scenes', default='gen:target:2000:1', help='fine-tuning scenes')
    p.add_argument('--eval-scenes', default='gen:target:200:1000,womd:test',
                   help='comma-separated held-out scene sets, one table each')
    p.add_argument('--seeds', type=int, default=1, help='training seeds of each fine-tuned row')
    p.add_argument('--opted-iterations', type=int, default=40, help='32 episodes each')
    p.add_argument('--rlft-iterations', type=int, default=120,
                   help='PPO iterations, 256 envs x 32 steps each')
    p.add_argument('--rlft-value-warmup', type=int, default=10)
    p.add_argument('--corridor-m', type=float, default=float('inf'),
                   help='corridor condition of the scene score; inf drops it, as the paper\'s '
                        'vectorized evaluation does')
    p.add_argument('--out', default='table3', help='<results-dir>/<out>.md and .json')
    p.add_argument('--results-dir', type=Path, default=REPO / 'results')
    p.add_argument('--runs-dir', type=Path, default=None,
                   help='where each row trains and keeps its result (default '
                        'runs/experiments/<out>); a finished row is read back, not re-run')
    args = p.parse_args(argv)
    from opted_sim.scenes.sources import load_scene_set
    from opted_teacher.lambda_labeller import teacher_sim_config
    from opted_teacher.policy import load_teacher, save_teacher
    from opted_common.run_folder import pin_settings
    from opted_common.runtime import keep_freed_memory
    from opted_student.vector_waypoint import (load_waypoint_student, save_waypoint_student,
                                               score_waypoint_student)
    waypoint_path = Path(args.waypoint_student) if args.waypoint_student else None
    if waypoint_path is not None and not waypoint_path.is_file():
        print(f'opted experiment table3: --waypoint-student: no file {waypoint_path}',
              file=sys.stderr)
        return 2
    teachers = {}
    for item in filter(None, args.teachers.split(',')):
        name, sep, path = item.partition('=')
        if not sep or not name or not path:
            print(f"opted experiment table3: --teachers item '{item}' is not 'name=path'",
                  file=sys.stderr)
            return 2
        if not Path(path).is_file():
            print(f"opted experiment table3: teacher '{name}': no file {path}", file=sys.stderr)
            return 2
        refused = vector_study_teacher(path)
        if refused:
            print(f"opted experiment table3: teacher '{name}': {refused}", file=sys.stderr)
            return 2
        teachers[name] = Path(path)
    if not teachers:
        print('opted experiment table3: --teachers names no teacher', file=sys.stderr)
        return 2
    if min(args.seeds, args.opted_iterations, args.waypoint_opted_iterations) < 1 or \
            args.rlft_iterations < 0:
        print('opted experiment table3: --seeds, --opted-iterations and '
              '--waypoint-opted-iterations must be >= 1, --rlft-iterations >= 0', file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    keep_freed_memory()
    started = time.perf_counter()
    metrics_config = metrics.MetricsConfig(corridor_m=args.corridor_m)
    student_path = Path(args.student)
    _, payload = load_teacher(student_path)
    sim_config = teacher_sim_config(payload, max_agents=32, max_roads=64)
    cells = sim_config.bank_config()
    eval_specs = [s for s in args.eval_scenes.split(',') if s]
    eval_banks = {spec: pack_scenes(load_scene_set(spec), cells) for spec in eval_specs}
    root = args.runs_dir or REPO / 'runs' / 'experiments' / args.out
    training: list = []     # the fine-tuning bank, packed on first use

    def training_bank():
        if not training:
            training.append(pack_scenes(load_scene_set(args.scenes, progress=True), cells))
        return training[0]

    def opted_with(teacher_path: Path, seed: int):
        model = load_teacher(student_path)[0]
        trainer = action_opted(model, load_teacher(teacher_path)[0], training_bank(),
                                sim_config, seed)
        kl = [trainer.train_iteration()['loss_last'] for _ in range(args.opted_iterations)]
        return model, {'episodes': trainer.episodes, 'kl_last': kl}

    def rlft(seed: int):
        ppo = rlft_trainer(load_teacher(student_path)[0], training_bank(), sim_config,
                           args.rlft_value_warmup, False, seed)
        for _ in range(args.rlft_iterations):
            ppo.train_iteration()
        return ppo.model, {'episodes': len(ppo.finished_returns), 'env_steps': ppo.env_steps}

    def waypoint_opted(teacher_path: Path, seed: int):
        from opted_teacher.lambda_labeller import lambda_from_checkpoint
        from opted_trainer.opted_waypoint import WaypointOptedTrainer
        model = load_waypoint_student(waypoint_path)[0]
        trainer = WaypointOptedTrainer(model, lambda_from_checkpoint(teacher_path, training_bank()),
                                       training_bank(), vector_opted_config(seed), sim_config)
        loss = [trainer.train_iteration()['loss_last']
                for _ in range(args.waypoint_opted_iterations)]
        return model, {'episodes': trainer.episodes, 'l1_last': loss}

    def extras(payload: dict) -> dict:
        """What a fine-tuned student's checkpoint keeps of its BC checkpoint's record."""
        return {k: v for k, v in payload.items()
                if k not in ('format', 'config', 'state_dict')}

    action = (load_teacher, save_teacher, vector_metrics, extras(payload))
    waypoint = (load_waypoint_student, save_waypoint_student, score_waypoint_student,
                extras(load_waypoint_student(waypoint_path)[1]) if waypoint_path else {})
    def where(path: Path) -> str:
        return str(Path(path).resolve())

    common = {'corridor_m': args.corridor_m}
    trained = {**common, 'scenes': args.scenes}
    # (row label, kind, [(run folder, the settings its result depends on, a checkpoint to
    # evaluate or a training that makes one)])
    plan = [(f'Teacher: {name}', action,
             [(slug(f'teacher-{name}'), {**common, 'checkpoint': where(path)}, path)])
            for name, path in teachers.items()]
    plan.append(('Action student (BC)', action,
                 [('action-student', {**common, 'checkpoint': where(student_path)}, student_path)]))
    seeds = range(args.seeds)
    if args.rlft_iterations:
        plan.append(('Action student + RLFT', action, [
            (f'rlft-s{s}', {**trained, 'student': where(student_path), 'seed': s,
                            'rlft_iterations': args.rlft_iterations,
                            'rlft_value_warmup': args.rlft_value_warmup}, lambda s=s: rlft(s))
            for s in seeds]))
    for name, path in teachers.items():
        plan.append((f'Action student + OPTED ({name})', action, [
            (slug(f'opted-{name}') + f'-s{s}',
             {**trained, 'student': where(student_path), 'teacher': where(path), 'seed': s,
              'opted_iterations': args.opted_iterations},
             lambda s=s, t=path: opted_with(t, s)) for s in seeds]))
    if waypoint_path is not None:
        plan.append(('Waypoint student (BC)', waypoint, [
            ('waypoint-student', {**common, 'checkpoint': where(waypoint_path)}, waypoint_path)]))
        name, path = next(iter(teachers.items()))
        plan.append((f'Waypoint student + OPTED ({name})', waypoint, [
            (slug(f'waypoint-opted-{name}') + f'-s{s}',
             {**trained, 'student': where(waypoint_path), 'teacher': where(path), 'seed': s,
              'opted_iterations': args.waypoint_opted_iterations},
             lambda s=s, t=path: waypoint_opted(t, s)) for s in seeds]))
    raw: dict[str, list[dict]] = {}
    made_by: dict[str, list] = {}       # per row folder: the commits that trained and scored it
    for label, (load, save, score, extra), runs in plan:
        raw[label] = []
        for folder, settings, source in runs:
            run = root / folder
            if not pin_settings(run, settings, 'opted experiment table3'):
                return 2            # a row made with other settings: it would be reused wrongly
            done = run / 'result.json'
            result = json.loads(done.read_text()) if done.exists() else {}
            missing = [spec for spec in eval_specs if spec not in result]
            if missing:             # finished rows are read back, not re-run
                row_started = time.perf_counter()
                if isinstance(source, Path):
                    model = load(source)[0]
                elif (run / 'student.pt').exists():    # trained before (or stopped before scoring)
                    model = load(run / 'student.pt')[0]
                else:
                    model, record = source()
                    save(run / 'student.pt', model, {**extra, 'fine_tuning': record})
                for spec in missing:
                    result[spec] = score(model.eval(), eval_banks[spec], sim_config,
                                         metrics_config)
                json_io.write_json(done, result)
                made = json.loads((run / 'made.json').read_text()) if (run / 'made.json').exists() \
                    else []
                made.append({'commit': commit(), 'specs': missing,
                             'wall_s': time.perf_counter() - row_started})
                write_text_atomic(run / 'made.json', json.dumps(made, indent=1))
                print(f'{label} [{folder}]: ' + ', '.join(
                    f"{spec} {result[spec]['scene_score']:.3f}" for spec in missing), flush=True)
            raw[label].append({spec: result[spec] for spec in eval_specs})
            if (run / 'made.json').exists():
                made_by[folder] = json.loads((run / 'made.json').read_text())
    wall = time.perf_counter() - started
    made = [m for ms in made_by.values() for m in ms]
    command = 'scripts/opted experiment table3 ' + shlex.join(argv if argv is not None
                                                                else sys.argv[2:])
    parts = [f'# Table III analogue: vectorized policies in the render-free simulator\n\n'
             f'Command: `{command.strip()}`  \nCommit: {commit()}  \nWall time of this '
             f'invocation: {wall:.0f} s (2 CPU cores; finished rows are reused from '
             f'{root}; the commit and wall time of each row: {args.out}.json, rows_made_by; '
             f'all rows together took {sum(m["wall_s"] for m in made):.0f} s, commits '
             f'{", ".join(sorted({m["commit"] for m in made}))})  '
             f'\nFine-tuning scenes: {args.scenes}; OPTED '
             f'{args.opted_iterations} iterations of 32 episodes, RLFT {args.rlft_iterations} PPO '
             f'iterations of 256 x 32 steps; {args.seeds} training seed(s) per fine-tuned row '
             f'(mean ± std where more than one). Scene score '
             + ('without the corridor condition, as the paper\'s vectorized study.'
                if math.isinf(args.corridor_m) else f'with a {args.corridor_m} m corridor.')
             + ' W_lon / W_lat: Wasserstein-1 distance between the absolute longitudinal / '
             'lateral jerk of the policy and of the human logs of the same scenes.\n']
    for spec in eval_specs:
        rows = {}
        for label, per_seed in raw.items():
            runs = [r[spec] for r in per_seed]
            rows[label] = ({k: {'mean': v} for k, v in runs[0].items()} if len(runs) == 1
                           else metrics.aggregate_over_seeds(runs))
        parts.append(f'\n## Held-out {spec}\n\n' + metrics.markdown_table(rows, TABLE3_COLUMNS))
    text = ''.join(parts)
    args.results_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.results_dir / f'{args.out}.md', text)
    json_io.write_json(args.results_dir / f'{args.out}.json',
                       {'command': command, 'commit': commit(), 'wall_s': wall, 'rows': raw,
                        'rows_made_by': made_by})
    print(text)
    return 0
