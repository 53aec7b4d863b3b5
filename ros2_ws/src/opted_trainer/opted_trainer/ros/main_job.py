"""`scripts/opted demo`: the main job. OPTED fine-tuning of the shipped camera student through the
ROS 2 graph on shipped real scenes, scored before and after, with the bag, a table and plots.

1. `opted graph --train opted` (graph.py): the simulator, camera student, MPC controller, the
   teacher's Lambda label service and the trainer node drive `--epochs` passes over `--scenes`
   (the real WOMD training ego-episodes) in lockstep; the trainer labels every visited state at
   the student's waypoint times (batched LabelStates calls), fills the FIFO buffer and, every
   `--scenes-per-iteration` episodes, updates the planning decoder, which the student reloads:
   the schedule of the in-process `opted finetune` and `experiment table1`. Everything on the bus
   is captured in an MCAP bag; `--graph-eval SPEC` also scores SPEC through the graph before and
   after (the trainer in eval mode).
2. The base and the fine-tuned student are scored closed loop on the training scenes and on
   held-out real episodes (`--heldout`, the test split, never trained or tuned on) with the same
   cores in process (closed_loop.drive; the graph drives a scene identically to 1e-6 m,
   tests/test_graph.py, and in process it is several times faster). The graph keeps one core
   busy, so the base student is scored in a second process while it trains, and the fine-tuned
   one on both scene sets at once after it.
3. The run folder (`--out`, default runs/demo/<UTC time>) gets `summary.md` (the table, the
   command, the wall time), `scores.png`, `curve.png`, and the graph's own `student.pt`,
   `log.csv`, `eval.json`, `args.json` and `bag/` (a resumed run, the same command and --out,
   writes its session's messages into `bag-2/`, `bag-3/`, ...).
"""
from __future__ import annotations

import argparse
import csv
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from opted_common import json_io
from opted_common.atomic import write_text_atomic
from opted_common.paths import repo_root
from opted_common.run_folder import save_figure
from opted_sim import metrics

REPO = repo_root()
DEFAULT_STUDENT = REPO / 'checkpoints' / 'student-ltf' / 'student.pt'
DEFAULT_TEACHER = REPO / 'checkpoints' / 'teacher-attention' / 'teacher.pt'
# What the table shows, in this order (keys of opted_sim.closed_loop.evaluate).
SHOWN = ('scene_score', 'km_per_infraction', 'collision_at_fault_rate', 'offroad_rate',
         'corridor_exit_rate', 'progress', 'jerk_w1_lon_mps3', 'jerk_w1_lat_mps3')


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='opted demo', description=__doc__.split('\n\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--checkpoint', type=Path, default=DEFAULT_STUDENT, help='student to fine-tune')
    p.add_argument('--teacher', type=Path, default=DEFAULT_TEACHER, help='teacher checkpoint')
    p.add_argument('--scenes', default='womd:train', help='training ego-episodes')
    p.add_argument('--heldout', default='womd:test',
                   help="held-out episodes scored in process before and after ('' skips)")
    p.add_argument('--epochs', type=int, default=2, help='passes over --scenes')
    p.add_argument('--scenes-per-iteration', type=int, default=32,
                   help='episodes between decoder updates (as opted finetune)')
    p.add_argument('--graph-eval', default='',
                   help='also score this scene set through the graph before and after')
    p.add_argument('--out', type=Path, default=None, help='run folder (default runs/demo/<time>)')
    p.add_argument('--no-bag', action='store_true', help='do not record the MCAP bag')
    p.add_argument('--threads', type=int, default=1, help='torch threads')
    return p


def closed_loop_scores(checkpoints: dict[str, Path], scenes: list | str,
                       threads: int = 1) -> dict[str, dict]:
    """Closed-loop metrics of each student on these scenes (or this scene set), through the
    renderer and the MPC."""
    import torch

    from opted_sim.bank import pack_scenes
    from opted_sim.render.rasterizer import Rasterizer
    from opted_sim.scenes.sources import load_scene_set
    from opted_student.driver import score_student
    from opted_student.models import load_student
    torch.set_num_threads(threads)
    scenes = load_scene_set(scenes) if isinstance(scenes, str) else scenes
    bank, renderer = pack_scenes(scenes), Rasterizer(scenes)
    out = {}
    for name, path in checkpoints.items():
        model = load_student(path)[0]
        out[name] = {k: float(v) for k, v in score_student(model, renderer, bank).items()
                     if isinstance(v, (int, float))}
    return out


def scoring_pool():
    """One process beside this one for closed-loop scoring: the graph's executor keeps one core
    busy, so the base student is scored on the other while the graph trains, and after it the two
    scene sets are scored at once (spawned: nothing of rclpy is inherited). A run that stops early
    terminates it, so an interrupted job does not wait for the scores."""
    import multiprocessing
    return multiprocessing.get_context('spawn').Pool(1)     # leaving `with` terminates it


def _rows(log_csv: Path) -> list[dict]:
    with open(log_csv, newline='') as f:
        return [r for r in csv.DictReader(f) if r['mode'] == 'train']


def plot_curve(rows: list[dict], png: Path) -> None:
    """Per training episode (log.csv rows): the label loss of the student's plans (before the
    update) and the buffer loss before and after each update."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    k = list(range(1, len(rows) + 1))
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(k, [float(r['loss']) for r in rows], '.-', label="episode's label loss (new states)")
    updated = [(i, r) for i, r in zip(k, rows) if r['iteration'] != '']
    ax.plot([i for i, _ in updated], [float(r['buffer_loss_before']) for _, r in updated],
            label='buffer loss before update')
    ax.plot([i for i, _ in updated], [float(r['buffer_loss_after']) for _, r in updated],
            label='buffer loss after update')
    ax.set_xlabel('training episode')
    ax.set_ylabel('weighted L1 to teacher labels (m)')
    ax.set_yscale('log')
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, png)


def plot_scores(table: dict[str, dict[str, dict]], png: Path) -> None:
    """Bars of the scene score and the infraction rates, before vs after, per scene set."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    import numpy as np
    keys = ('scene_score', 'collision_at_fault_rate', 'offroad_rate', 'corridor_exit_rate')
    fig, axes = plt.subplots(1, len(table), figsize=(5 * len(table), 3.5), squeeze=False)
    for ax, (title, phases) in zip(axes[0], table.items()):
        x = np.arange(len(keys))
        for j, (phase, result) in enumerate(phases.items()):
            ax.bar(x + (j - 0.5) * 0.38, [result.get(k, np.nan) for k in keys], 0.38, label=phase)
        ax.set_xticks(x, [k.replace('_rate', '').replace('_', ' ') for k in keys], fontsize=8)
        ax.set_ylim(0, 1)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, png)


def summary_markdown(command: str, table: dict[str, dict[str, dict]], rows: list[dict],
                     wall_s: float, out: Path) -> str:
    lines = ['# OPTED fine-tuning through the ROS 2 graph (`scripts/opted demo`)', '',
             f'Command: `{command}`  ', f'Wall time: {wall_s:.0f} s  ',
             f'Training episodes: {len(rows)}, labelled states: '
             f'{sum(int(r["states"]) for r in rows)}, decoder updates: '
             f'{sum(r["iteration"] != "" for r in rows)}', '']
    for title, phases in table.items():
        lines += [f'## {title}', '', metrics.markdown_table(
            {phase: {k: {'mean': v} for k, v in result.items() if k in SHOWN}
             for phase, result in phases.items()}), '']
    written = bags(out)
    lines += ['Files: `student.pt` (the fine-tuned student), `log.csv` (one row per episode), '
              '`scores.json`, `curve.png`, `scores.png`'
              + (', ' + ', '.join(f'`{b.name}/`' for b in written)
                 + ' (MCAP, one per session of the run; `scripts/opted replay` scores its '
                   'episodes again)' if written else '') + '.', '']
    return '\n'.join(lines)


def _bag_session(name: str) -> int | None:
    """1 for bag/, K for bag-K/, None for any other name."""
    if name == 'bag':
        return 1
    return int(name[4:]) if name.startswith('bag-') and name[4:].isdigit() else None


def bags(out: Path) -> list[Path]:
    """The run's bags in the order they were written: bag/, then bag-2/, bag-3/, ..."""
    found = [b for b in out.glob('bag*') if b.is_dir() and _bag_session(b.name) is not None]
    return sorted(found, key=lambda b: _bag_session(b.name))


def next_bag(out: Path) -> Path:
    """Where this session's bag goes: out/bag, or out/bag-K after the run's earlier bags (a
    resumed run writes a new bag and leaves the earlier ones as they were)."""
    written = bags(out)
    return out / (f'bag-{_bag_session(written[-1].name) + 1}' if written else 'bag')


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    argv = list(sys.argv[1:] if argv is None else argv)
    for path, what in ((args.checkpoint, 'student'), (args.teacher, 'teacher')):
        if not path.is_file():
            raise SystemExit(f'opted demo: no {what} checkpoint at {path}')
    if args.epochs < 1:
        raise SystemExit(f'opted demo: --epochs must be >= 1 (got {args.epochs})')
    out = args.out or REPO / 'runs' / 'demo' / datetime.now(timezone.utc).strftime('%Y%m%d-%H%M%S')
    from opted_sim.scenes.sources import load_scene_set
    # Loaded once here, so a bad scene set fails before ROS starts (the graph loads its own).
    sets = {spec: load_scene_set(spec) for spec in (args.scenes, args.heldout, args.graph_eval)
            if spec}
    started = time.perf_counter()
    print(f'OPTED through the ROS graph: {args.epochs} passes over {args.scenes}; run folder '
          f'{out}', flush=True)
    from opted_trainer.ros import graph
    graph_argv = ['--train', 'opted', '--checkpoint', str(args.checkpoint),
                  '--teacher', str(args.teacher), '--scenes', args.scenes,
                  '--epochs', str(args.epochs),
                  '--scenes-per-iteration', str(args.scenes_per_iteration),
                  '--run-dir', str(out), '--threads', str(args.threads)]
    if args.graph_eval:
        graph_argv += ['--eval-scenes', args.graph_eval]
    if not args.no_bag:
        graph_argv += ['--bag', str(next_bag(out))]
    specs = [(title, spec) for title, spec in (('training scenes', args.scenes),
                                                ('held-out scenes', args.heldout)) if spec]
    with scoring_pool() as pool:
        base = {spec: pool.apply_async(closed_loop_scores, ({'base': args.checkpoint}, spec,
                                                            args.threads)) for _, spec in specs}
        status = graph.main(graph_argv)
        if status:
            return status
        rows = _rows(out / 'log.csv')
        if len(rows) < args.epochs * len(sets[args.scenes]) or \
                not (out / 'student.pt').is_file():
            print(f'opted demo: the graph run stopped after {len(rows)} training episodes; it '
                  f'resumes with the same command and --out {out}')
            return 1
        table = {}
        if args.graph_eval:
            scores = json_io.read_json(out / 'eval.json')
            table[f'{args.graph_eval}, through the graph'] = {
                'base': scores['before'], '+ OPTED': scores['after']}
        tuned = {'+ OPTED': out / 'student.pt'}
        print('scoring the fine-tuned student on ' + ' and '.join(
            f'{title} {spec}' for title, spec in specs) + ' ...', flush=True)
        # the first set in the other process, the others here, at the same time
        later = {spec: pool.apply_async(closed_loop_scores, (tuned, spec, args.threads))
                 for _, spec in specs[:1]}
        here = {spec: closed_loop_scores(tuned, sets[spec], args.threads) for _, spec in specs[1:]}
        scored = {}
        for title, spec in specs:
            after = later[spec].get() if spec in later else here[spec]
            scored[spec] = {**base[spec].get(), **after}
            table[f'{title.capitalize()} ({spec}), in process'] = scored[spec]
    json_io.write_json(out / 'scores.json', scored)
    plot_curve(rows, out / 'curve.png')
    plot_scores(table, out / 'scores.png')
    text = summary_markdown('scripts/opted demo ' + ' '.join(argv), table, rows,
                            time.perf_counter() - started, out)
    write_text_atomic(out / 'summary.md', text)
    print('\n' + text)
    print(f'summary: {out / "summary.md"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
