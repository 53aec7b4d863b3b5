"""The camera students: a frozen-able image backbone and a planning decoder, kept apart.

- `LTFStudent` (LTF-like): one front frame -> CNN latent; the decoder reads the latent, the ego's
  speed and acceleration and the navigation command, and regresses 8 waypoints at 0.5 s.
- `VaVAMStudent` (VaVAM-like): a short video (frame stack, early fusion) -> CNN latent; no speed
  input; a flow-matching head whose velocity field is integrated with Euler steps from one fixed
  noise sample (so inference is deterministic) to 6 waypoints at 0.5 s.

Both expose `encode(frames) -> latent` (what a buffer caches when the backbone is frozen) and
`plan(latent, speed, accel, command) -> waypoints (B, K, 2)` in metres, x forward, y left in
`base_link`. Checkpoints are self-contained (config + tensors) and load with weights_only=True.

The decoder alone travels as bytes (`decoder_state_bytes`, `load_decoder_bytes`): what the OPTED
trainer publishes after an update (opted_interfaces/DecoderWeights) for students in other
processes or on other machines; the receiving side loads it with weights_only=True only and
refuses a payload whose hash, architecture or tensors do not match, its model left unchanged.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from opted_sim.render.camera import CameraSpec
from opted_student.ego_motion import GroundOdometry, OdometrySpeedHead
from opted_student.observation import CameraObservation

FORMAT = 'opted-student-1'
KINDS = ('ltf', 'vavam')
# Waypoints are regressed in these units: metres / scale (x forward reaches ~80 m at 20 m/s).
WAYPOINT_SCALE = (10.0, 2.0)
# s per simulator step: the logs and the simulator run at 10 Hz (SimConfig.dt, GeneratorConfig.dt).
SIM_DT_S = 0.1


@dataclass(frozen=True)
class StudentConfig:
    kind: str = field(default='ltf', metadata={'doc': "'ltf' (single frame + speed) or 'vavam' "
                                                     "(video, flow matching)"})
    waypoints: int = field(default=8, metadata={'doc': 'planned waypoints'})
    spacing_s: float = field(default=0.5, metadata={'doc': 's between waypoints'})
    frames: int = field(default=1, metadata={'doc': 'frames per observation (video context)'})
    frame_stride: int = field(default=1, metadata={'doc': 'simulator steps between frames'})
    width: int = field(default=32, metadata={'doc': 'channels of the first conv layer'})
    latent: int = field(default=256, metadata={'doc': 'backbone latent size'})
    hidden: int = field(default=256, metadata={'doc': 'decoder hidden width'})
    flow_steps: int = field(default=10, metadata={'doc': 'Euler steps of the flow-matching head'})
    ego_motion: bool = field(default=False, metadata={
        'doc': 'VaVAM: estimate the ego speed from the video (an auxiliary head trained on the '
               "car's measured speed, never an input) and let the flow model the plan's offset "
               'from driving on at that estimate'})
    odometry: bool = field(default=False, metadata={
        'doc': "VaVAM with ego_motion: read the speed by ground-plane visual odometry "
               "(opted_student.ego_motion: the video's road surface registered under candidate "
               'motions through the known camera calibration) instead of from the CNN latent; '
               'wants a textured road (camera.ground_texture > 0)'})
    camera: CameraSpec = CameraSpec()

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"StudentConfig.kind: '{self.kind}' is not one of {KINDS}")
        if self.waypoints < 1 or self.frames < 1 or self.frame_stride < 1:
            raise ValueError('StudentConfig: waypoints, frames and frame_stride must be >= 1')
        if self.odometry and not (self.kind == 'vavam' and self.ego_motion and self.frames >= 2):
            raise ValueError(f'StudentConfig.odometry needs a vavam student with ego_motion and '
                             f'at least 2 frames (kind {self.kind!r}, ego_motion '
                             f'{self.ego_motion}, frames {self.frames})')

    @property
    def times(self) -> np.ndarray:
        return self.spacing_s * np.arange(1, self.waypoints + 1)


def ltf_config(**kw) -> StudentConfig:
    return StudentConfig(kind='ltf', waypoints=8, frames=1, **kw)


# The VaVAM-like student's camera: the default one with a textured road surface, which its
# ground-plane odometry reads the ego's motion from.
VAVAM_GROUND_TEXTURE = 0.15


def vavam_config(**kw) -> StudentConfig:
    kw.setdefault('ego_motion', True)
    kw.setdefault('odometry', kw['ego_motion'])
    kw.setdefault('camera', CameraSpec(ground_texture=VAVAM_GROUND_TEXTURE if kw['odometry']
                                       else 0.0))
    return StudentConfig(kind='vavam', waypoints=6, frames=4, frame_stride=2, **kw)


def frames_to_tensor(frames: np.ndarray) -> torch.Tensor:
    """(B, F, C, H, W, 3) uint8 -> (B, F * C * 3, H, W) float in [-1, 1] (early fusion)."""
    x = torch.from_numpy(np.ascontiguousarray(frames))
    b, f, c, h, w, _ = x.shape
    x = x.permute(0, 1, 2, 5, 3, 4).reshape(b, f * c * 3, h, w)
    return x.float().div_(127.5).sub_(1.0)


class ConvBackbone(nn.Module):
    """Five stride-2 convolutions (GroupNorm, GELU) and a linear map of the 1/32 feature grid: the
    flattening keeps where in the image a feature lies, which a planner needs. channels_last: run
    the convolutions in that memory format (the same sums; on this CPU 1 ms faster per step at
    batch 1 for the video student's 21 input channels, no faster for one frame's 3)."""

    def __init__(self, in_channels: int, width: int, latent: int, height: int, image_width: int,
                 channels_last: bool = False):
        super().__init__()
        self.channels_last = channels_last
        chans = [in_channels, width, int(width * 1.5), width * 2, width * 3, width * 4]
        layers = []
        for i in range(5):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(chans[i], chans[i + 1], k, stride=2, padding=k // 2),
                       nn.GroupNorm(math.gcd(8, chans[i + 1]), chans[i + 1]), nn.GELU()]
        self.conv = nn.Sequential(*layers)
        grid = math.ceil(height / 32) * math.ceil(image_width / 32)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(chans[-1] * grid, latent), nn.GELU())
        if channels_last:
            self.conv.to(memory_format=torch.channels_last)

    def forward(self, x):
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.head(self.conv(x))


def _one_hot(command: torch.Tensor) -> torch.Tensor:
    return nn.functional.one_hot(command.long(), 3).float()


class _Student(nn.Module):
    def __init__(self, config: StudentConfig):
        super().__init__()
        self.config = config
        cam = config.camera
        self.backbone = ConvBackbone(self.input_channels(config), config.width, config.latent,
                                     cam.height_px, cam.width_px,
                                     channels_last=config.kind == 'vavam')
        self.register_buffer('scale', torch.tensor(WAYPOINT_SCALE, dtype=torch.float32))
        self.register_buffer('times', torch.tensor(config.times, dtype=torch.float32))

    @staticmethod
    def input_channels(config: StudentConfig) -> int:
        return 3 * config.frames

    @property
    def latent_size(self) -> int:
        """Width of `encode`'s output (what a buffer caches per state)."""
        return self.config.latent

    def encode(self, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
        x = frames if isinstance(frames, torch.Tensor) else frames_to_tensor(frames)
        return self.perceive(x)

    def perceive(self, x: torch.Tensor) -> torch.Tensor:
        """Frames as `frames_to_tensor` lays them out -> the latent."""
        return self.backbone(self.prepare(x))

    def prepare(self, x: torch.Tensor) -> torch.Tensor:
        return x

    # Modules that read the image (frozen with the backbone; their outputs derive from the latent).
    PERCEPTION = ('backbone',)

    def _perception(self, name: str) -> bool:
        return name.split('.', 1)[0] in self.PERCEPTION

    def freeze_backbone(self, frozen: bool = True):
        for name, module in self.named_children():
            if self._perception(name):
                for p in module.parameters():
                    p.requires_grad_(not frozen)
                module.train(not frozen and self.training)

    @property
    def perception_parameters(self):
        """The backbone and whatever reads only its latent for perception (frozen together)."""
        return [p for n, p in self.named_parameters() if self._perception(n)]

    @property
    def decoder_parameters(self):
        return [p for n, p in self.named_parameters() if not self._perception(n)]

    def decoder_state_dict(self) -> dict[str, torch.Tensor]:
        """The state dict's entries outside the perception modules: the decoder's parameters and
        buffers (what OPTED trains and a student loads from the trainer; `decoder_state_bytes`)."""
        return {k: v for k, v in self.state_dict().items() if not self._perception(k)}

    def forward(self, obs: CameraObservation) -> torch.Tensor:
        """(B, K, 2) waypoints in metres."""
        return self.plan(self.encode(obs.frames), *measurements_to_tensors(obs))

    def plan_loss(self, latent, speed, accel, command, target, weights=None):
        """Eq. (3) on the plan the student drives: the weighted L1 (metres) between `plan` and
        the targets, weights as in `waypoint_weights` (the LTF-like student's `loss`)."""
        return weighted_l1(self.plan(latent, speed, accel, command), target, weights)


def measurements_to_tensors(obs: CameraObservation):
    return (torch.as_tensor(obs.speed, dtype=torch.float32),
            torch.as_tensor(obs.accel, dtype=torch.float32),
            torch.as_tensor(obs.command, dtype=torch.int64))


class LTFStudent(_Student):
    """The decoder regresses the plan's offset from driving on at the measured speed, straight
    ahead (an inductive bias of ours: the constant-velocity plan is right to ~1 m at 3 s in
    cruising traffic, so the network spends its capacity on the road ahead)."""

    def __init__(self, config: StudentConfig = ltf_config()):
        super().__init__(config)
        k = config.waypoints
        self.decoder = nn.Sequential(
            nn.Linear(config.latent + 2 + 3, config.hidden), nn.GELU(),
            nn.Linear(config.hidden, config.hidden), nn.GELU(),
            nn.Linear(config.hidden, 2 * k))

    def plan(self, latent, speed, accel, command):
        measured = torch.stack([speed / 10.0, accel / 3.0], dim=1)
        out = self.decoder(torch.cat([latent, measured, _one_hot(command)], dim=1))
        prior = torch.zeros(latent.shape[0], self.config.waypoints, 2)
        prior[..., 0] = speed[:, None] * self.times[None]
        return prior + out.view(-1, self.config.waypoints, 2) * self.scale

    def loss(self, latent, speed, accel, command, target, weights=None):
        """Weighted L1 over waypoints (Eq. 3), in metres; weights as in `waypoint_weights`."""
        return weighted_l1(self.plan(latent, speed, accel, command), target, weights)


def waypoint_weights(weights, batch: int, k: int, dtype=torch.float32) -> torch.Tensor:
    """(B, K) per-sample waypoint weights, each row summing to 1: None is uniform; (K,) is alpha_k
    for every sample; (B, K) is alpha_k times a validity mask (rows that are all zero stay 0)."""
    w = torch.ones(batch, k, dtype=dtype) if weights is None else \
        torch.as_tensor(weights, dtype=dtype).expand(batch, k)
    return w / w.sum(-1, keepdim=True).clamp_min(1e-12)


def weighted_l1(pred, target, weights=None):
    """Eq. (3): sum_k alpha_k |w_k - w*_k|_1, averaged over the batch."""
    b, k = pred.shape[:2]
    return ((pred - target).abs().sum(-1) * waypoint_weights(weights, b, k)).sum(-1).mean()


def _time_embedding(t: torch.Tensor, size: int = 16) -> torch.Tensor:
    freqs = torch.exp(torch.arange(size // 2, dtype=torch.float32) * (-math.log(100.0) / (size // 2)))
    angles = t[:, None] * freqs[None] * 2 * math.pi
    return torch.cat([angles.sin(), angles.cos()], dim=1)


class VaVAMStudent(_Student):
    """Flow matching (rectified flow): x_t = (1 - t) x_0 + t x_1, the net regresses x_1 - x_0;
    inference integrates dx/dt = v(x, t) from the fixed sample x_0 = `noise` (zeros) over t in
    [0, 1], in per-waypoint standardised units.

    With `config.ego_motion` the student also reads its own speed off the video: `speed_head` maps
    the latent to a speed estimate, trained on the car's measured speed (a training target only;
    the student never receives it), and the flow models the plan's offset from driving straight on
    at the estimated speed, the prior the LTF-like student gets from its speedometer.

    With `config.odometry` the latent is the CNN's followed by the features of `GroundOdometry`
    (the road's cost volume under candidate motions between successive frames), and the speed
    head reads those: the geometric estimate plus a learned correction. The flow reads both."""

    PERCEPTION = ('backbone', 'speed_head', 'odometry')

    @staticmethod
    def input_channels(config: StudentConfig) -> int:
        return 3 * config.frames + 3 * (config.frames - 1)

    def prepare(self, x: torch.Tensor) -> torch.Tensor:
        """Early fusion of the frames and their successive differences: the motion channels make
        the ego's speed, which this student is not told, directly visible to the first layer."""
        return torch.cat([x, x[:, 3:] - x[:, :-3]], dim=1)

    def set_target_stats(self, mean: np.ndarray, std: np.ndarray):
        """Per-waypoint mean and std (K, 2) of the flow's targets (the waypoints, or with
        ego_motion their offsets from the constant-speed prior; see `fit_target_stats`): the flow
        runs in these standardised units (noise and data on one scale), stored with the weights."""
        self.target_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.target_std.copy_(torch.as_tensor(std, dtype=torch.float32).clamp_min(0.05))

    def fit_target_stats(self, targets: np.ndarray, speed: np.ndarray):
        """Set the standardisation from training waypoints (B, K, 2) and measured speeds (B,)."""
        flow_target = np.array(targets, dtype=np.float64)
        if self.config.ego_motion:
            flow_target[..., 0] -= np.asarray(speed)[:, None] * self.config.times[None]
        self.set_target_stats(flow_target.mean(0), flow_target.std(0))

    def __init__(self, config: StudentConfig = vavam_config()):
        super().__init__(config)
        k = config.waypoints
        self.register_buffer('target_mean', torch.zeros(k, 2))
        self.register_buffer('target_std', torch.tensor(WAYPOINT_SCALE).expand(k, 2).clone())
        if config.odometry:
            self.odometry = GroundOdometry(config.camera, config.frames,
                                           config.frame_stride * SIM_DT_S)
        self.velocity = nn.Sequential(
            nn.Linear(2 * k + 16 + self.latent_size + 3, config.hidden), nn.GELU(),
            nn.Linear(config.hidden, config.hidden), nn.GELU(),
            nn.Linear(config.hidden, 2 * k))
        if config.odometry:
            self.speed_head = OdometrySpeedHead(self.odometry)
        elif config.ego_motion:
            self.speed_head = nn.Sequential(nn.Linear(config.latent, 64), nn.GELU(),
                                            nn.Linear(64, 1))
        # The fixed noise sample inference starts from: the noise distribution's mean, so the plan
        # is the flow's central one (measured on held-out pretrain scenes at step 250 of BC: ADE@3 s
        # 2.0 m from zeros vs 3.9 m from one N(0, I) draw).
        self.register_buffer('noise', torch.zeros(2 * k))

    @property
    def latent_size(self) -> int:
        return self.config.latent + (self.odometry.features if self.config.odometry else 0)

    def perceive(self, x: torch.Tensor) -> torch.Tensor:
        latent = super().perceive(x)
        if self.config.odometry:
            latent = torch.cat([latent, self.odometry(x)], dim=1)
        return latent

    def estimate_speed(self, latent: torch.Tensor) -> torch.Tensor:
        """(B,) m/s read off the video (ego_motion students; zeros otherwise)."""
        if not self.config.ego_motion:
            return torch.zeros(latent.shape[0])
        if self.config.odometry:
            return self.speed_head(latent[:, self.config.latent:])
        return nn.functional.softplus(self.speed_head(latent)[:, 0]) * 10.0

    def _prior(self, latent: torch.Tensor, speed: torch.Tensor | None = None) -> torch.Tensor:
        """(B, K, 2) plan of driving straight on (zeros without ego_motion): at the estimated
        speed when planning; in training at the measured `speed`, so the flow learns the offset
        from the true constant-speed plan and the speed head alone answers for reading the
        speed (with a raw estimate the flow's targets start tens of standard deviations out)."""
        prior = torch.zeros(latent.shape[0], self.config.waypoints, 2)
        if self.config.ego_motion:
            v = self.estimate_speed(latent).detach() if speed is None else speed
            prior[..., 0] = v[:, None] * self.times[None]
        return prior

    def _v(self, x, t, latent, command):
        return self.velocity(torch.cat([x, _time_embedding(t), latent, _one_hot(command)], dim=1))

    def plan(self, latent, speed=None, accel=None, command=None):
        """speed and accel are not inputs of this student (VaVAM sees only video)."""
        b = latent.shape[0]
        x = self.noise.expand(b, -1).clone()
        n = self.config.flow_steps
        for i in range(n):
            t = torch.full((b,), i / n)
            x = x + self._v(x, t, latent, command) / n
        return self._prior(latent) + x.view(b, self.config.waypoints, 2) * self.target_std + \
            self.target_mean

    def loss(self, latent, speed, accel, command, target, weights=None):
        """Flow-matching loss on the normalised target; `weights` (K,) weight the waypoints. With
        ego_motion, plus the speed estimate's L1 error to the measured `speed` (in units of
        10 m/s); the speed is a training target here, never an input."""
        b, k = target.shape[0], self.config.waypoints
        x1 = ((target - self._prior(latent, speed) - self.target_mean) / self.target_std
              ).reshape(b, 2 * k)
        x0 = torch.randn_like(x1)
        t = torch.rand(b)
        xt = (1 - t[:, None]) * x0 + t[:, None] * x1
        err = (self._v(xt, t, latent, command) - (x1 - x0)).pow(2).view(b, k, 2).sum(-1)
        flow = (err * waypoint_weights(weights, b, k)).sum(-1).mean()
        if not self.config.ego_motion or speed is None:
            return flow
        return flow + (self.estimate_speed(latent) - speed).abs().mean() / 10.0


def build_student(config: StudentConfig) -> _Student:
    return (LTFStudent if config.kind == 'ltf' else VaVAMStudent)(config)


def _config_from_dict(d: dict) -> StudentConfig:
    d = dict(d)
    d['camera'] = CameraSpec(**d['camera'])
    return StudentConfig(**d)


def save_student(path, model: _Student, extra: dict | None = None):
    """Self-contained checkpoint (config + tensors), written atomically."""
    from opted_common.checkpoint import save_checkpoint
    save_checkpoint(path, FORMAT, model, extra)


def load_student(path) -> tuple[_Student, dict]:
    from opted_common.checkpoint import load_payload
    payload = load_payload(path, FORMAT, 'student')
    model = build_student(_config_from_dict(payload['config']))
    model.load_state_dict(payload['state_dict'])
    model.eval()
    return model, payload


# ------------------------------------------------------------------------- the decoder as bytes
def architecture_json(config: StudentConfig) -> str:
    """The student's architecture (its whole StudentConfig) as canonical JSON: what a decoder
    payload says it was trained for (DecoderWeights.student_config)."""
    return json.dumps(dataclasses.asdict(config), sort_keys=True, separators=(',', ':'))


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def decoder_state_bytes(model: _Student) -> bytes:
    """The decoder's tensors (`decoder_state_dict`) serialised with torch.save: a payload
    `load_decoder_bytes` reads with weights_only=True."""
    stream = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in model.decoder_state_dict().items()}, stream)
    return stream.getvalue()


def _differences(ours: dict, theirs: dict, prefix: str = '') -> list[str]:
    out = []
    for key in sorted(set(ours) | set(theirs)):
        a, b = ours.get(key, '<missing>'), theirs.get(key, '<missing>')
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f'{prefix}{key}.')
        elif a != b:
            out.append(f'{prefix}{key} {b!r} (this student: {a!r})')
    return out


def load_decoder_bytes(model: _Student, data: bytes, sha256: str | None = None,
                       student_config: str | None = None) -> None:
    """Load a `decoder_state_bytes` payload into `model`'s decoder (the perception modules stay).

    sha256: the payload's hex SHA-256 as sent (checked when given); student_config: the sender's
    `architecture_json` (checked when given: it must be this student's). The payload is read with
    torch.load(weights_only=True) only, and must hold exactly the decoder's tensors, each of this
    model's shape and dtype. Anything else raises a ValueError naming what is wrong, and the model
    is left unchanged."""
    data = bytes(data)
    if sha256 is not None and sha256_hex(data).lower() != sha256.strip().lower():
        raise ValueError(f'sha256 mismatch: the {len(data)} bytes hash to {sha256_hex(data)}, '
                         f'the sender says {sha256 or "(empty)"}')
    if student_config is not None:
        try:
            theirs = json.loads(student_config)
        except ValueError as exc:
            raise ValueError(f'student_config is not JSON: {exc}') from None
        ours = dataclasses.asdict(model.config)
        if not isinstance(theirs, dict):
            raise ValueError(f'student_config is not a StudentConfig object: {student_config!r}')
        if theirs != json.loads(json.dumps(ours)):
            diff = _differences(json.loads(json.dumps(ours)), theirs)
            raise ValueError('a different student architecture: ' + '; '.join(diff))
    try:
        state = torch.load(io.BytesIO(data), map_location='cpu', weights_only=True)
    except Exception as exc:         # malformed bytes fail anywhere in the (safe) unpickler
        first = (str(exc).splitlines() or [''])[0][:200]
        raise ValueError(f'payload of {len(data)} bytes is not a tensors-only torch.save: '
                         f'{type(exc).__name__}: {first}') from None
    if not isinstance(state, dict) or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise ValueError(f'payload is a {type(state).__name__}, not a state dict of tensors')
    expected = model.decoder_state_dict()
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or unexpected:
        raise ValueError('the tensors are not this decoder\'s:'
                         + (f' missing {missing}' if missing else '')
                         + (f' unexpected {unexpected}' if unexpected else ''))
    wrong = [f'{k} {tuple(v.shape)} {v.dtype} (this decoder: {tuple(expected[k].shape)} '
             f'{expected[k].dtype})' for k, v in state.items()
             if v.shape != expected[k].shape or v.dtype != expected[k].dtype]
    if wrong:
        raise ValueError('tensor shapes differ: ' + '; '.join(wrong))
    model.load_state_dict(state, strict=False)
