"""Helpers the ROS and student tests share: a tiny student, spinning until a condition holds,
one torch thread, the trainer tests' two hand scenes and log-replay labeller, the
parked-car loop of the label-window tests, and an `opted graph`
process interrupted while it drives."""
import contextlib
import os
import subprocess
import sys
import time

import torch


def small_student(seed=0):
    """An untrained LTF-like student small enough for tests (64x32 camera, narrow layers)."""
    from opted_sim.render.camera import CameraSpec
    from opted_student.models import build_student, ltf_config
    torch.manual_seed(seed)
    return build_student(ltf_config(width=16, latent=32, hidden=64,
                                    camera=CameraSpec(width_px=64, height_px=32)))


def two_hand_scenes(prefix: str, steps: int):
    """Two hand scenes of `steps` log steps at different ego speeds (8 and 5 m/s, so states of
    one are not mistaken for the other's), scene ids '<prefix>#a' and '<prefix>#b'."""
    import dataclasses
    from hand_scenes import scene_with
    return [dataclasses.replace(scene_with([(30.0, 3.5, 0.0, 4.5, 2.0)], ego_speed=8.0,
                                           steps=steps), scene_id=f'{prefix}#a'),
            dataclasses.replace(scene_with([], ego_speed=5.0, steps=steps),
                                scene_id=f'{prefix}#b')]


def parked_car_loop():
    """A scene whose student (untrained, width 8, seed 0) drives into a car parked in its lane 25 m
    ahead (log at 8 m/s for 3 s), with a log-replaying Lambda: (scene, bank, model, labeller)."""
    from hand_scenes import scene_with
    from opted_sim.bank import pack_scenes
    from opted_sim.render.camera import CameraSpec
    from opted_sim.simulator import Simulator
    from opted_student.models import build_student, ltf_config
    from opted_teacher.lambda_labeller import Lambda, LogReplayTeacher
    scene = scene_with([(25.0, 0.0, 0.0, 4.5, 2.0)], ego_speed=8.0, steps=31)
    bank = pack_scenes([scene])
    torch.manual_seed(0)
    model = build_student(ltf_config(width=8, latent=32, hidden=64,
                                     camera=CameraSpec(width_px=64, height_px=32)))
    return scene, bank, model, Lambda(Simulator(bank, 1), LogReplayTeacher(), horizon_steps=40)


def log_replay_labeller(scenes):
    """A label service's labeller over `scenes`: Lambda driving the log's own actions."""
    from opted_sim.bank import pack_scenes
    from opted_sim.simulator import Simulator
    from opted_teacher.lambda_labeller import Lambda, LogReplayTeacher, TeacherLabeller
    return TeacherLabeller(Lambda(Simulator(pack_scenes(scenes), 1), LogReplayTeacher(), 40))


def spin_until(executor, predicate, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)
    return predicate()


@contextlib.contextmanager
def torch_threads(count):
    threads = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def interrupt_graph_while_driving(args, log, signal_number, after_s=1.0):
    """Run `opted graph --realtime <args>` with its output in `log`, send `signal_number` once
    its simulator has published a /clock of at least `after_s` (listened to from here, over
    ROS), and return the exit code (the process is killed if it does not stop in 60 s). At 10 Hz
    of wall time the scene's 9 s drive is still going then, however fast the machine."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('interrupter', context=context)
    clock = []
    node.create_subscription(Clock, '/clock', lambda m: clock.append(
        m.clock.sec + 1e-9 * m.clock.nanosec), 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    with open(log, 'wb') as out:
        proc = subprocess.Popen([sys.executable, '-m', 'opted_trainer.cli', 'graph',
                                 '--realtime', *args],
                                env=dict(os.environ), stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120.0
        while not (clock and clock[-1] >= after_s) and time.monotonic() < deadline \
                and proc.poll() is None:
            executor.spin_once(timeout_sec=0.05)
        node.destroy_node()
        context.try_shutdown()
        proc.send_signal(signal_number)
        return proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
