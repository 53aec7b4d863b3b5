"""Camera students: the observation type, the navigation command, the frame history, open-loop
samples from logs, the two models (shapes, determinism, frozen backbone, checkpoints, the decoder
as bytes and what a student refuses of them); their training is test_student_training.py."""
import dataclasses
import math
import re

import numpy as np
import pytest
import torch
from hand_scenes import scene_with, straight_road
from helpers import torch_threads
from student_helpers import CAMERA, SMALL, observation

from opted_sim.bank import pack_scenes
from opted_sim.render.rasterizer import Rasterizer
from opted_sim.scenes.model import AgentLogs, AgentType
from opted_sim.simulator import Simulator
from opted_student.data import LogSamples, ade, constant_velocity, to_local
from opted_student.models import (LTFStudent, VaVAMStudent, architecture_json, build_student,
                                  decoder_state_bytes, frames_to_tensor, load_decoder_bytes,
                                  load_student, ltf_config, measurements_to_tensors, save_student,
                                  sha256_hex, vavam_config, weighted_l1)
from opted_student.observation import CameraObservation, Command, StudentObserver, \
    navigation_command

AWAY = (-1000.0, 0.0, 0.0, 4.5, 1.9)


@pytest.fixture(autouse=True)
def _one_thread():
    with torch_threads(1):
        yield


def route_scene(path_xy, steps=91):
    """A scene whose only agent, the ego, is logged along `path_xy` (steps, 2), heading along it."""
    base = scene_with([], steps=steps)
    xy = np.asarray(path_xy, np.float32)[None]
    d = np.gradient(xy[0].astype(np.float64), axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0]).astype(np.float32)[None]
    vel = (d / 0.1).astype(np.float32)[None]
    a = base.agents
    logs = AgentLogs(xy=xy, yaw=yaw, velocity=vel, valid=np.ones((1, steps), bool),
                     length=a.length, width=a.width, height=a.height,
                     types=np.full(1, AgentType.VEHICLE, np.int8), ids=a.ids)
    return dataclasses.replace(base, agents=logs).validate()


def turn_path(side, speed=10.0, straight=10.0, radius=15.0, steps=91):
    """Straight along +x for `straight` m, a quarter circle of `radius` to the left (side=+1) or
    right (-1), then straight on along +-y; one point per 0.1 s at `speed`."""
    s = speed * 0.1 * np.arange(steps)
    arc = 0.5 * math.pi * radius
    out = np.zeros((steps, 2))
    for i, si in enumerate(s):
        if si <= straight:
            out[i] = (si, 0.0)
        elif si <= straight + arc:
            phi = (si - straight) / radius
            out[i] = (straight + radius * math.sin(phi), side * radius * (1 - math.cos(phi)))
        else:
            out[i] = (straight + radius, side * (radius + si - straight - arc))
    return out


def command_at(scene, step=0):
    bank = pack_scenes([scene])
    pose = Simulator(bank, 1).log_ego_state(np.array([0]), np.array([step]))
    return int(navigation_command(bank, np.array([0]), pose)[0])


# --- observation ---------------------------------------------------------------------------------

def test_camera_observation_rejects_wrong_dtype_and_shape_naming_the_field():
    good = observation(2, 1)
    with pytest.raises(ValueError, match='frames'):
        CameraObservation(good.frames.astype(np.float32), good.speed, good.accel, good.command)
    with pytest.raises(ValueError, match='frames'):
        CameraObservation(good.frames[:, 0], good.speed, good.accel, good.command)
    with pytest.raises(ValueError, match='frames'):
        CameraObservation(good.frames[..., :1], good.speed, good.accel, good.command)
    for name in ('speed', 'accel', 'command'):
        fields = dict(frames=good.frames, speed=good.speed, accel=good.accel,
                      command=good.command)
        fields[name] = np.zeros(3)
        with pytest.raises(ValueError, match=f'CameraObservation.{name}'):
            CameraObservation(**fields)
    assert CameraObservation(good.frames, good.speed, good.accel, good.command).batch == 2


def test_navigation_command_straight_left_right():
    straight = np.column_stack([np.arange(91) * 1.0, np.zeros(91)])
    assert command_at(route_scene(straight)) == Command.STRAIGHT
    assert command_at(route_scene(turn_path(+1))) == Command.LEFT
    assert command_at(route_scene(turn_path(-1))) == Command.RIGHT
    # A lane change (3.5 m sideways over 30 m) is not a turn.
    x = np.arange(91) * 1.0
    lane_change = np.column_stack([x, 3.5 * np.clip((x - 10.0) / 30.0, 0.0, 1.0)])
    assert command_at(route_scene(lane_change)) == Command.STRAIGHT
    # The command is relative to the ego's heading: once through the turn it is straight again.
    assert command_at(route_scene(turn_path(+1)), step=50) == Command.STRAIGHT
    # A batch mixes commands, row by row.
    scenes = [route_scene(turn_path(+1)), route_scene(straight), route_scene(turn_path(-1))]
    bank = pack_scenes(scenes)
    rows = np.arange(3)
    pose = Simulator(bank, 1).log_ego_state(rows, np.zeros(3, np.int64))
    assert navigation_command(bank, rows, pose).tolist() == [Command.LEFT, Command.STRAIGHT,
                                                             Command.RIGHT]


class CountingRenderer:
    """Every image of the n-th render() call (from 0) has pixel value n; each call's steps and
    ego states are kept in `calls_made`."""

    def __init__(self):
        self.calls, self.calls_made = 0, []

    def render(self, bank, scenes, steps, ego, cameras, rng=None):
        c = cameras[0]
        out = np.full((len(scenes), len(cameras), c.height_px, c.width_px, 3), self.calls,
                      np.uint8)
        self.calls += 1
        self.calls_made.append((np.array(steps), np.array(ego)))
        return out


def test_student_observer_frame_history_strided_oldest_first():
    scene = scene_with([AWAY])
    bank = pack_scenes([scene, scene])
    sim = Simulator(bank, 1)
    renderer = CountingRenderer()
    observer = StudentObserver(renderer, [CAMERA], frames=3, frame_stride=2)
    scenes = np.array([0, 1])

    def call_of(time):
        """The render call that drew the camera at `time` (steps from the first observe): call 0
        is step 0's image, calls 1-4 the history before it (4, 3, 2, 1 steps back), then one per
        step."""
        return 0 if time == 0 else (5 + time if time < 0 else 4 + time)

    for t in range(8):
        ego = sim.log_ego_state(scenes, np.full(2, t))
        obs = observer.observe(bank, scenes, np.full(2, t), ego)
        assert obs.frames.shape == (2, 3, 1, CAMERA.height_px, CAMERA.width_px, 3)
        expected = [call_of(t - 4), call_of(t - 2), call_of(t)]
        assert [int(obs.frames[0, j].min()) for j in range(3)] == expected
        assert [int(obs.frames[1, j].max()) for j in range(3)] == expected
        assert np.allclose(obs.speed, 10.0) and obs.command.tolist() == [Command.STRAIGHT] * 2
    # The history before step 0 shows the ego put back along its heading at its speed (10 m/s,
    # 0.1 s steps), the other agents at the log's first step.
    start = sim.log_ego_state(scenes, np.zeros(2, np.int64))
    for call, back in zip(range(1, 5), (4, 3, 2, 1)):
        steps, ego = renderer.calls_made[call]
        assert steps.tolist() == [0, 0]
        assert np.allclose(ego[:, 0], start[:, 0] - back * 1.0) and np.allclose(ego[:, 1:],
                                                                                  start[:, 1:])
    # reset() starts a new history; a single-frame observer renders no history.
    observer.reset()
    obs = observer.observe(bank, scenes, np.zeros(2, np.int64), start)
    assert [int(obs.frames[0, j].min()) for j in range(3)] == [13, 15, 12]
    single = StudentObserver(CountingRenderer(), [CAMERA])
    assert np.all(single.observe(bank, scenes, np.zeros(2, np.int64), start).frames == 0)
    assert single.renderer.calls == 1


def test_past_frames_share_the_newest_frames_look_and_leave_the_stream_as_before():
    """With a random look, the history's images are drawn from the newest image's generator
    state, and the caller's generator ends where one render would have left it."""
    scene = scene_with([AWAY], roads=straight_road())
    bank = pack_scenes([scene])
    renderer = Rasterizer([scene])
    ego = Simulator(bank, 1).log_ego_state(np.zeros(1, np.int64), np.zeros(1, np.int64))
    ego[:, 3] = 0.0                                    # standing: every past image is the same view
    video = StudentObserver(renderer, [CAMERA], frames=2, frame_stride=1)
    rng, twin = np.random.default_rng(5), np.random.default_rng(5)
    obs = video.observe(bank, np.zeros(1, np.int64), np.zeros(1, np.int64), ego, rng)
    single = renderer.render(bank, np.zeros(1, np.int64), np.zeros(1, np.int64), ego, [CAMERA],
                             twin)
    assert np.array_equal(obs.frames[:, 0], single) and np.array_equal(obs.frames[:, 1], single)
    assert rng.integers(1 << 30) == twin.integers(1 << 30)


# --- open-loop data ------------------------------------------------------------------------------

def test_to_local_hand_computed():
    pose = np.array([[1.0, 2.0, math.pi / 2], [0.0, 0.0, 0.0], [3.0, -1.0, math.pi / 6]])
    xy = np.array([[[1.0, 5.0], [0.0, 2.0]],           # 3 m ahead; 1 m to the left (west)
                   [[2.0, -1.0], [-4.0, 0.5]],          # identity pose
                   [[3.0 + math.sqrt(3.0), 0.0], [3.0, -1.0]]])   # 2 m along the heading
    local = to_local(pose, xy)
    assert local.shape == (3, 2, 2)
    assert np.allclose(local[0], [[3.0, 0.0], [0.0, 1.0]])
    assert np.allclose(local[1], xy[1])
    assert np.allclose(local[2], [[2.0, 0.0], [0.0, 0.0]])


def test_ade_counts_only_waypoints_up_to_3_s():
    times = 0.5 * np.arange(1, 9)                       # 0.5 ... 4 s, 3 s is waypoint 6
    target = np.zeros((2, 8, 2))
    pred = np.zeros((2, 8, 2))
    pred[0, 0] = (3.0, 4.0)                             # 5 m at 0.5 s
    pred[0, 5] = (0.0, -1.0)                            # 1 m at 3 s: counts
    pred[0, 6:] = 100.0                                 # after 3 s: ignored
    pred[1, :6, 0] = 2.0                                # 2 m everywhere up to 3 s
    assert ade(pred, target, times) == pytest.approx((5 + 1 + 6 * 2) / 12)
    assert ade(pred, target, times, horizon_s=0.5) == pytest.approx((5 + 2) / 2)


def test_constant_velocity():
    cv = constant_velocity(np.array([0.0, 10.0]), np.array([0.5, 1.0, 2.0]))
    assert cv.shape == (2, 3, 2)
    assert np.allclose(cv[0], 0.0)
    assert np.allclose(cv[1], [[5.0, 0.0], [10.0, 0.0], [20.0, 0.0]])


class StepRenderer:
    """Images whose pixel value is the log step rendered; records the rng's first draw."""

    def __init__(self):
        self.draws = []

    def render(self, bank, scenes, steps, ego, cameras, rng=None):
        c = cameras[0]
        self.draws.append(None if rng is None else float(rng.random()))
        out = np.empty((len(scenes), len(cameras), c.height_px, c.width_px, 3), np.uint8)
        out[:] = np.asarray(steps, np.uint8)[:, None, None, None, None]
        return out


def test_log_samples_targets_and_valid_steps():
    v = 12.0
    bank = pack_scenes([scene_with([AWAY], ego_speed=v)])
    ltf = LogSamples(bank, ltf_config(**SMALL))
    # 91 log steps, 4 s of future (40 steps): samples at t = 0 ... 50, one frame each.
    assert ltf.index[:, 0].tolist() == [0] * 51 and ltf.index[:, 1].tolist() == list(range(51))
    obs, target = ltf.batch(np.arange(len(ltf)), StepRenderer())
    k = np.arange(1, 9)
    assert target.shape == (51, 8, 2)
    assert np.allclose(target[..., 0], v * 0.5 * k, atol=0.03)
    assert np.allclose(target[..., 1], 0.0, atol=0.03)
    assert np.allclose(obs.speed, v) and np.all(obs.command == Command.STRAIGHT)
    assert np.array_equal(obs.frames[:, 0, 0, 0, 0, 0], np.arange(51))

    # Video student: frames at t - 6, t - 4, t - 2, t and 3 s of future: t = 6 ... 60.
    renderer = StepRenderer()
    video = LogSamples(bank, vavam_config(**SMALL))
    assert video.index[:, 1].tolist() == list(range(6, 61))
    rows = np.array([0, 10, len(video) - 1])
    obs, target = video.batch(rows, renderer, seed=5)
    t = video.index[rows, 1]
    assert obs.frames.shape == (3, 4, 1, CAMERA.height_px, CAMERA.width_px, 3)
    assert np.array_equal(obs.frames[:, :, 0, 0, 0, 0], t[:, None] + np.array([-6, -4, -2, 0]))
    assert np.allclose(target[..., 0], v * 0.5 * np.arange(1, 7), atol=0.03)
    # One seeded look for every frame of a sample.
    assert len(set(renderer.draws)) == 1 and renderer.draws[0] is not None


def test_log_samples_skip_steps_whose_frames_or_future_are_not_logged():
    scene = scene_with([AWAY])
    valid = scene.agents.valid.copy()
    valid[0, 20] = False                                # one missing ego step
    bank = pack_scenes([dataclasses.replace(
        scene, agents=dataclasses.replace(scene.agents, valid=valid))])
    steps = set(LogSamples(bank, ltf_config(**SMALL)).index[:, 1].tolist())
    # A sample at t needs t and t + 5 k (k = 1 ... 8): step 20 rules out t = 0, 5, 10, 15, 20.
    assert steps == set(range(51)) - {0, 5, 10, 15, 20}
    with pytest.raises(ValueError, match='no scene'):
        LogSamples(pack_scenes([scene_with([AWAY], steps=30)]), ltf_config(**SMALL))


# --- models --------------------------------------------------------------------------------------

def test_output_and_latent_shapes():
    ltf, vavam = LTFStudent(ltf_config(**SMALL)).eval(), VaVAMStudent(vavam_config(**SMALL)).eval()
    with torch.inference_mode():
        assert ltf(observation(3, 1)).shape == (3, 8, 2)
        assert vavam(observation(3, 4)).shape == (3, 6, 2)
        assert ltf.encode(observation(3, 1).frames).shape == (3, 32)
        # The VaVAM latent: the CNN's 32 values, then 3 frame pairs of odometry features (49
        # speed bins, 7 yaw bins, the two soft arg-minima).
        assert vavam.encode(observation(2, 4).frames).shape == (2, 32 + 3 * (49 + 7 + 2))
        assert vavam.latent_size == 206 and ltf.latent_size == 32
        plain = VaVAMStudent(vavam_config(**SMALL, odometry=False))
        assert plain.encode(observation(2, 4).frames).shape == (2, 32)
        x = frames_to_tensor(observation(2, 4).frames)
        assert x.shape == (2, 12, CAMERA.height_px, CAMERA.width_px)
        assert x.min() >= -1.0 and x.max() <= 1.0


def test_vavam_is_deterministic_and_blind_to_speed_unlike_ltf():
    torch.manual_seed(0)
    vavam = VaVAMStudent(vavam_config(**SMALL)).eval()
    ltf = LTFStudent(ltf_config(**SMALL)).eval()
    with torch.inference_mode():
        a = vavam(observation(2, 4))
        torch.manual_seed(123)                          # the global generator plays no part
        b = vavam(observation(2, 4))
        fast = observation(2, 4, speed=np.array([25.0, 0.0]))
        fast.accel[:] = (2.5, -3.0)
        c = vavam(fast)
        assert torch.equal(a, b) and torch.equal(a, c)
        # ... while the video it sees does change the plan,
        assert not torch.equal(a, vavam(observation(2, 4, seed=1)))
        # and the LTF student reads the measured speed.
        assert not torch.allclose(ltf(observation(2, 1)),
                                  ltf(observation(2, 1, speed=np.array([25.0, 0.0]))))


@pytest.mark.parametrize('make', [ltf_config, vavam_config])
def test_freeze_backbone_leaves_only_the_decoder_trainable(make):
    model = build_student(make(**SMALL))
    model.train()
    model.freeze_backbone()
    perception = model.perception_parameters
    backbone = {id(p) for p in perception}
    assert {id(p) for p in model.backbone.parameters()} <= backbone
    if make is vavam_config:     # the speed estimate reads the latent: frozen with the backbone
        assert {id(p) for p in model.speed_head.parameters()} <= backbone
    assert backbone and all(not p.requires_grad for p in perception)
    decoder = model.decoder_parameters
    assert decoder and not backbone & {id(p) for p in decoder}
    assert all(p.requires_grad for p in decoder)
    # Every parameter is either perception or decoder.
    assert len(backbone) + len(decoder) == len(list(model.parameters()))
    obs = observation(2, model.config.frames)
    target = torch.zeros(2, model.config.waypoints, 2)
    model.loss(model.encode(obs.frames), *measurements_to_tensors(obs), target).backward()
    assert all(p.grad is None for p in perception)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in decoder)
    model.freeze_backbone(False)
    assert all(p.requires_grad for p in perception)


def test_weighted_l1_hand_computed():
    pred = torch.zeros(2, 2, 2)
    target = torch.tensor([[[1.0, 2.0], [3.0, -1.0]],      # L1 per waypoint 3, 4
                           [[0.0, 0.0], [0.0, 2.0]]])     # 0, 2
    assert weighted_l1(pred, target).item() == pytest.approx(((3 + 4) / 2 + (0 + 2) / 2) / 2)
    weighted = weighted_l1(pred, target, [0.25, 0.75]).item()
    assert weighted == pytest.approx(((0.25 * 3 + 0.75 * 4) + (0.75 * 2)) / 2)
    # (K,) weights are normalised to sum 1; (B, K) rows are a validity mask, normalised per row.
    assert weighted_l1(pred, target, [1.0, 3.0]).item() == pytest.approx(weighted)
    masked = weighted_l1(pred, target, torch.tensor([[1.0, 1.0], [0.0, 1.0]])).item()
    assert masked == pytest.approx(((3 + 4) / 2 + 2) / 2)
    empty = weighted_l1(pred, target, torch.tensor([[1.0, 1.0], [0.0, 0.0]])).item()
    assert empty == pytest.approx((3 + 4) / 2 / 2)


@pytest.mark.parametrize('make', [ltf_config, vavam_config])
def test_checkpoint_round_trip(tmp_path, make):
    torch.manual_seed(1)
    model = build_student(make(**SMALL)).eval()
    path = tmp_path / 'student.pt'
    save_student(path, model, {'steps': 7})
    loaded, payload = load_student(path)
    assert type(loaded) is type(model) and loaded.config == model.config
    assert payload['steps'] == 7 and not loaded.training
    obs = observation(2, model.config.frames)
    with torch.inference_mode():
        assert torch.equal(model(obs), loaded(obs))


def test_loading_something_else_fails_naming_the_file(tmp_path):
    text = tmp_path / 'notes.txt'
    text.write_text('not a checkpoint')
    with pytest.raises(ValueError, match=re.escape(str(text))):
        load_student(text)
    other = tmp_path / 'other.pt'
    torch.save({'state_dict': {}}, other)
    with pytest.raises(ValueError, match=re.escape(str(other)) + ".*format"):
        load_student(other)
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / 'missing.pt'))):
        load_student(tmp_path / 'missing.pt')


def _payload(model):
    data = decoder_state_bytes(model)
    return data, sha256_hex(data), architecture_json(model.config)


@pytest.mark.parametrize('make', [ltf_config, vavam_config])
def test_decoder_bytes_carry_exactly_the_decoder(make):
    """What the trainer publishes: the decoder's tensors (not the perception modules: backbone,
    VaVAM's speed head), which load bit-exact into a student of the same architecture."""
    torch.manual_seed(1)
    trained = build_student(make(**SMALL)).eval()
    torch.manual_seed(2)
    student = build_student(make(**SMALL)).eval()
    perception = {k: v.clone() for k, v in student.state_dict().items() if student._perception(k)}
    assert perception and not set(perception) & set(trained.decoder_state_dict())
    load_decoder_bytes(student, *_payload(trained))
    for key, value in student.state_dict().items():
        assert torch.equal(value, perception[key] if key in perception
                           else trained.state_dict()[key]), key
    # ... so it plans as the trained decoder on its own perception (VaVAM's prior reads the
    # speed head: the trainer's and the student's are the same one, both frozen from a checkpoint)
    trained.load_state_dict(perception, strict=False)
    obs = observation(2, student.config.frames)
    with torch.inference_mode():
        latent = student.encode(obs.frames)
        assert torch.equal(student.plan(latent, *measurements_to_tensors(obs)),
                           trained.plan(latent, *measurements_to_tensors(obs)))


def test_a_decoder_payload_that_does_not_fit_is_refused_naming_why_and_changes_nothing():
    torch.manual_seed(1)
    sent = build_student(ltf_config(**SMALL))
    student = build_student(ltf_config(**SMALL))
    before = {k: v.clone() for k, v in student.state_dict().items()}
    data, sha, config = _payload(sent)
    narrower = build_student(ltf_config(**{**SMALL, 'hidden': 32}))
    narrow, narrow_sha, narrow_config = _payload(narrower)
    video = build_student(vavam_config(**SMALL))
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF

    class Evil:
        def __reduce__(self):
            return (exec, ("raise SystemExit('unpickled')",))

    import io
    import pickle
    evil = io.BytesIO()
    torch.save({'decoder.0.weight': Evil()}, evil)
    cases = [
        ((bytes(flipped), sha, config), 'sha256 mismatch'),             # corrupted on the way
        ((data, '', config), 'sha256 mismatch'),
        ((data, sha, narrow_config), r'a different student architecture: hidden 32 \(this '
                                     r'student: 64\)'),
        ((narrow, narrow_sha, config), r'tensor shapes differ: decoder\.0\.weight \(32, 37\)'),
        ((narrow, narrow_sha, narrow_config), 'different student architecture'),
        ((_payload(video)[0], None, None), r"not this decoder's: missing \['decoder"),
        ((b'not a payload', None, None), 'not a tensors-only torch.save'),
        ((pickle.dumps(Evil()), None, None), 'not a tensors-only torch.save'),   # no pickle
        ((evil.getvalue(), None, None), 'not a tensors-only torch.save'),
        ((data, sha, '{"kind": "ltf"'), 'student_config is not JSON'),
    ]
    for (payload, digest, architecture), reason in cases:
        with pytest.raises(ValueError, match=reason):
            load_decoder_bytes(student, payload, digest, architecture)
        assert all(torch.equal(v, before[k]) for k, v in student.state_dict().items()), reason
    # a tensor's dtype is part of the fit too
    state = {k: v.double() if k == 'decoder.4.bias' else v
             for k, v in sent.decoder_state_dict().items()}
    stream = io.BytesIO()
    torch.save(state, stream)
    with pytest.raises(ValueError, match=r'decoder\.4\.bias \(16,\) torch\.float64'):
        load_decoder_bytes(student, stream.getvalue())
    load_decoder_bytes(student, data, sha, config)                      # and the right one loads
    assert all(torch.equal(student.state_dict()[k], v)
               for k, v in sent.decoder_state_dict().items())


# --- behaviour cloning learns --------------------------------------------------------------------
