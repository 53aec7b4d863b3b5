"""`scripts/opted bench mpc`: solve time per control step of each MPC solver on one core.

Runs the same few hundred closed-loop tracking problems (straight, curve, stop, highway lane
change; each control step is one problem, warm-started from the step before, as in use) with
each solver, with and without the friction circle, pinned to one CPU core, and reports the
median and 95th percentile of the wall time of `TrackingMPC.solve` (plan validation, reference,
solve). The last line printed is one JSON object with the figures.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from opted_control import tracking
from opted_control.mpc import MPCConfig, TrackingMPC

RUNS = {  # JSON key prefix -> (solver, friction circle)
    'fast': ('fatrop', False),
    'ipopt': ('ipopt', False),
    'fast_friction': ('fatrop', True),
    'ipopt_friction': ('ipopt', True),
}


def scenarios(model: str) -> list[tuple[str, tracking.Trajectory, np.ndarray]]:
    """(name, trajectory, initial state) of the benchmark problems for `model`."""
    def start(speed, y=0.0, yaw=0.0):
        return tracking.initial_state(model, speed, y=y, yaw=yaw)
    return [
        ('straight 5 m/s', tracking.straight(5.0), start(4.0, y=0.5)),
        ('straight 15 m/s', tracking.straight(15.0), start(13.0, y=-0.3)),
        ('straight 25 m/s', tracking.straight(25.0), start(25.0, y=1.0, yaw=0.03)),
        ('curve r30 8 m/s', tracking.curve(8.0, 30.0), start(8.0)),
        ('curve r-60 12 m/s', tracking.curve(12.0, -60.0), start(11.0, y=0.3)),
        ('curve r150 18 m/s', tracking.curve(18.0, 150.0), start(18.0)),
        ('stop from 8 m/s', tracking.stop(8.0, 2.5), start(8.0)),
        ('stop from 12 m/s', tracking.stop(12.0, 3.0), start(12.0)),
        ('stop from 20 m/s', tracking.stop(20.0, 4.0), start(20.0)),
        ('highway 30 m/s', tracking.lane_change(30.0, 3.5, 4.0), start(30.0)),
        ('highway 35 m/s', tracking.lane_change(35.0, -3.5, 5.0), start(35.0)),
        ('highway 28 m/s', tracking.lane_change(28.0, 3.5, 3.0), start(27.0)),
    ]


def measure(config: MPCConfig, problems, steps: int) -> dict:
    """Closed loops of `steps` over every problem; solve-time statistics over all steps."""
    controller = TrackingMPC(config)
    # One untimed step first: the reference kernel loads from numba's cache on first use.
    tracking.run(controller, problems[0][1], problems[0][2], 1)
    times, iterations, successes = [], [], []
    cpu_start = time.thread_time()
    for _, trajectory, initial in problems:
        log = tracking.run(controller, trajectory, initial, steps)
        times += [r.solve_time_s * 1e3 for r in log.results]
        iterations += [r.iterations for r in log.results]
        successes += [r.success for r in log.results]
    cpu_ms = (time.thread_time() - cpu_start) * 1e3
    times = np.asarray(times)
    return {'median_ms': float(np.median(times)), 'p95_ms': float(np.percentile(times, 95)),
            'max_ms': float(times.max()), 'iterations_median': float(np.median(iterations)),
            'success_rate': float(np.mean(successes)), 'problems': len(times),
            # CPU time of the whole loop, simulation included: robust to a busy machine.
            'cpu_per_step_ms': cpu_ms / len(times)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='opted bench mpc', description=__doc__.split('\n')[0])
    parser.add_argument('--steps', type=int, default=40, help='control steps per scenario')
    parser.add_argument('--model', choices=('kinematic', 'dynamic'), default='kinematic',
                        help='prediction model (and the executor that matches it)')
    parser.add_argument('--core', type=int, default=None,
                        help='CPU core to pin to (default: the last one this process may use)')
    args = parser.parse_args(argv)
    # CasADi loads its solver plugins (and their BLAS) when the first solver is built, so this
    # still keeps them single-threaded; pinning makes the figures per core in any case.
    for name in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
        os.environ[name] = '1'
    core = None
    if hasattr(os, 'sched_setaffinity'):
        core = args.core if args.core is not None else max(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {core})

    problems = scenarios(args.model)
    figures = {'model': args.model, 'fast_solver': RUNS['fast'][0], 'core': core}
    print(f'MPC solve time per control step ({args.model} model, core {core}, '
          f'{len(problems)} scenarios x {args.steps} steps, warm-started)')
    for key, (solver, friction) in RUNS.items():
        result = measure(MPCConfig(model=args.model, solver=solver, friction_circle=friction),
                         problems, args.steps)
        label = f'{solver}{" + friction circle" if friction else ""}'
        print(f'  {label:24s} median {result["median_ms"]:.3f} ms  p95 {result["p95_ms"]:.3f} ms'
              f'  max {result["max_ms"]:.2f} ms  iterations {result["iterations_median"]:.0f}'
              f'  converged {100 * result["success_rate"]:.1f} % of {result["problems"]}'
              f'  (CPU per step with simulation {result["cpu_per_step_ms"]:.3f} ms)')
        figures.update({f'{key}_{name}': value for name, value in result.items()})
    print(json.dumps(figures))
    return 0


if __name__ == '__main__':
    sys.exit(main())
