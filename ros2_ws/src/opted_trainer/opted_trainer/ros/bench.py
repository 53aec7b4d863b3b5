"""`opted bench graph`: the full ROS driving graph (simulator + camera student + MPC controller,
one process, one SingleThreadedExecutor, one 256x128 camera).

1. Lockstep: steps per second of wall time over one held-out real scene (womd:test, scene 1 by
   default), from the publication of step 0 to that of the last step.
2. Per-hop latency, from the wall time each node published its message for stamp t (timed
   at the publishers, so executor ordering cannot shift it): image -> plan (the student:
   delivery + pairing + inference), plan -> command (the controller: MPC solve), command ->
   next step (the simulator: step, scene state, rendering) and the whole step.
3. Real time: the simulator in `mode:=realtime` steps on a 10 Hz wall timer with the latest
   command over a 20 s generated scene; a step whose own command had not arrived when the timer
   fired is a missed deadline.

The student is the shipped checkpoints/student-ltf/student.pt when present, else a fresh
(untrained, same architecture and cost) LTF student. Torch runs on one thread by default.
Prints readable lines, then one JSON line: lockstep_hz, hop_latency_ms, realtime_missed (and
context).
"""
from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HOPS = ('image_to_plan', 'plan_to_command', 'command_to_next_step', 'step')


class PublishTimes:
    """Wall time (monotonic s) of the first publication of each stamp on hooked publishers."""

    def __init__(self):
        self.times: dict[str, dict[int, float]] = {}

    def hook(self, name: str, publisher, stamp_of):
        seen = self.times.setdefault(name, {})
        publish = publisher.publish

        def timed(msg):
            seen.setdefault(stamp_of(msg), time.monotonic())
            return publish(msg)
        publisher.publish = timed


def _summary(values_s: list[float]) -> dict[str, float]:
    ms = 1000.0 * np.asarray(values_s, np.float64)
    if not len(ms):
        return {'mean': float('nan'), 'p50': float('nan'), 'p95': float('nan'), 'n': 0}
    return {'mean': float(ms.mean()), 'p50': float(np.percentile(ms, 50)),
            'p95': float(np.percentile(ms, 95)), 'max': float(ms.max()), 'n': int(len(ms))}


def _instrument(graph) -> PublishTimes:
    from opted_common.ros.sync import stamp_ns
    times = PublishTimes()
    times.hook('state', graph.sim.clock_pub, lambda m: stamp_ns(m.clock))
    times.hook('image', graph.sim.image_pubs[0], lambda m: stamp_ns(m.header.stamp))
    times.hook('plan', graph.student.plan_pub, lambda m: stamp_ns(m.header.stamp))
    times.hook('command', graph.controller.command_pub, lambda m: stamp_ns(m.header.stamp))
    return times


def hop_latencies(times: PublishTimes, dt_ns: int) -> dict[str, dict[str, float]]:
    t = times.times
    hops = {name: [] for name in HOPS}
    for stamp in sorted(t['state']):
        following = stamp + dt_ns
        if following not in t['state']:
            continue
        if stamp in t['image'] and stamp in t['plan']:
            hops['image_to_plan'].append(t['plan'][stamp] - t['image'][stamp])
        if stamp in t['plan'] and stamp in t['command']:
            hops['plan_to_command'].append(t['command'][stamp] - t['plan'][stamp])
        if stamp in t['command']:
            hops['command_to_next_step'].append(t['state'][following] - t['command'][stamp])
        hops['step'].append(t['state'][following] - t['state'][stamp])
    return {name: _summary(values) for name, values in hops.items()}


def _run(checkpoint, scenes, scene_index, sim_parameters=(), steps=None):
    import rclpy
    from opted_common.ros import network
    from opted_trainer.ros.graph import DrivingGraph
    context = rclpy.Context()
    network.init(context=context)
    try:
        graph = DrivingGraph(checkpoint, scenes, scene_index, context=context,
                             sim_parameters=list(sim_parameters))
        try:
            times = _instrument(graph)
            recording = graph.run(steps)
            return graph, times, recording
        finally:
            graph.close()
    finally:
        context.try_shutdown()


def twenty_second_scene(seconds: float, seed: int = 0):
    """A generated target-domain scene `seconds` long (its own domain name, so its id cannot
    be mistaken for a 9.1 s scene of the corpus)."""
    from opted_sim.scenes import generator
    steps = int(round(seconds / 0.1)) + 1
    config = replace(generator.DOMAINS['target'], name=f'target-{seconds:g}s', num_steps=steps)
    return generator.generate_scene(config, seed, 0)


def main(argv=None) -> int:
    import torch
    from opted_student.models import build_student, load_student, ltf_config, save_student
    from opted_student.ros.student_node import DEFAULT_CHECKPOINT
    from rclpy.parameter import Parameter

    parser = argparse.ArgumentParser(prog='opted bench graph', description=__doc__.splitlines()[0])
    parser.add_argument('--checkpoint', type=Path, default=None,
                        help='student checkpoint (default: the shipped LTF student, else a fresh '
                             'one)')
    parser.add_argument('--scenes', default='womd:test', help='scene set of the lockstep run')
    parser.add_argument('--scene-index', type=int, default=1)
    parser.add_argument('--steps', type=int, default=None, help='lockstep steps (default: the log)')
    parser.add_argument('--realtime-s', type=float, default=20.0,
                        help='length of the real-time scene, s (0: skip)')
    parser.add_argument('--threads', type=int, default=1, help='torch threads')
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as tmp:
        checkpoint, source = args.checkpoint, 'given'
        if checkpoint is None and DEFAULT_CHECKPOINT.is_file():
            checkpoint, source = DEFAULT_CHECKPOINT, 'shipped'
        elif checkpoint is None:
            checkpoint, source = Path(tmp) / 'student.pt', 'fresh (untrained)'
            torch.manual_seed(0)
            save_student(checkpoint, build_student(ltf_config()))
        model, _ = load_student(checkpoint)
        camera = model.config.camera
        print(f'student: {model.config.kind} from {checkpoint} ({source}), camera {camera.name} '
              f'{camera.width_px}x{camera.height_px}; torch threads {torch.get_num_threads()}; '
              f'{platform.processor() or platform.machine()}')

        graph, times, recording = _run(checkpoint, args.scenes, args.scene_index,
                                       steps=args.steps)
        dt_ns = int(round(graph.sim.sim.config.dt * 1e9))
        stamps = sorted(times.times['state'])
        elapsed = times.times['state'][stamps[-1]] - times.times['state'][stamps[0]]
        lockstep_hz = (len(stamps) - 1) / elapsed if elapsed > 0 else float('nan')
        hops = hop_latencies(times, dt_ns)
        print(f'lockstep: {graph.sim.bank.scene_ids[0]}, {len(stamps) - 1} steps in '
              f'{elapsed:.2f} s = {lockstep_hz:.1f} steps/s ({lockstep_hz / 10.0:.1f}x real time)')
        for name in HOPS:
            h = hops[name]
            print(f'  {name:22s} mean {h["mean"]:7.2f} ms  p50 {h["p50"]:7.2f}  p95 '
                  f'{h["p95"]:7.2f}  max {h.get("max", float("nan")):7.2f}  (n {h["n"]})')

        realtime = {'missed': None, 'steps': 0}
        if args.realtime_s > 0:
            scene = twenty_second_scene(args.realtime_s)
            rt_graph, rt_times, _ = _run(checkpoint, [scene], 0, sim_parameters=[
                Parameter('mode', value='realtime')])
            rt_hops = hop_latencies(rt_times, dt_ns)
            realtime = {'missed': int(rt_graph.sim.missed_steps),
                        'steps': int(rt_graph.sim.commands_applied),
                        'scene': scene.scene_id,
                        'step_ms': rt_hops['step'],
                        'image_to_command_ms_mean': rt_hops['image_to_plan']['mean']
                        + rt_hops['plan_to_command']['mean']}
            print(f'realtime: {scene.scene_id} ({args.realtime_s:g} s at 10 Hz wall time): '
                  f'{realtime["missed"]}/{realtime["steps"]} steps missed their command; step '
                  f'period mean {rt_hops["step"]["mean"]:.1f} ms, p95 '
                  f'{rt_hops["step"]["p95"]:.1f} ms')

    report = {'lockstep_hz': lockstep_hz, 'hop_latency_ms': hops,
              'realtime_missed': realtime['missed'], 'realtime_steps': realtime['steps'],
              'realtime': realtime, 'checkpoint': str(checkpoint), 'checkpoint_source': source,
              'camera': f'{camera.width_px}x{camera.height_px}',
              'scene': graph.sim.bank.scene_ids[0],
              'threads': torch.get_num_threads(), 'states': recording.steps}
    print(json.dumps(report, allow_nan=True))
    return 0
