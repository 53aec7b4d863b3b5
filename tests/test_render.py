"""Camera renderer: pixels of hand-built scenes where geometry says, depth order, clipping,
determinism, intrinsics and the CameraInfo numbers."""
import dataclasses
import math

import numpy as np
import pytest
from hand_scenes import scene_with

from opted_sim.bank import pack_scenes
from opted_sim.render.appearance import canonical_appearance
from opted_sim.render.camera import CameraSpec, camera_info, check_rig
from opted_sim.render.config import RasterConfig
from opted_sim.render.interface import Renderer
from opted_sim.render.primitives import Ground
from opted_sim.render.rasterizer import Rasterizer
from opted_sim.scenes.model import LightState, LineColour, LineStyle, RoadGraph, RoadType, \
    TrafficLights

CAMERA = CameraSpec()           # 256 x 128, 90 degrees, 1.9 m ahead of the rear axle, 1.5 m up
AWAY = (-1000.0, 0.0, 0.0, 4.5, 1.9)   # an agent parked out of every view keeps indices stable


def two_lane_road(extra=()):
    """Lanes at y = +-1.75 from x = -50 to 200, a solid white line at y = 0 between them, road
    edges at y = +-3.5; `extra`: more (polyline, type, style, colour) tuples."""
    rows = [(np.array([[-50.0, y], [200.0, y]]), RoadType.LANE, 0, 0) for y in (-1.75, 1.75)]
    rows += [(np.array([[-50.0, y], [200.0, y]]), RoadType.ROAD_EDGE, 0, 0) for y in (-3.5, 3.5)]
    rows.append((np.array([[-50.0, 0.0], [200.0, 0.0]]), RoadType.ROAD_LINE, LineStyle.SOLID,
                 LineColour.WHITE))
    rows += list(extra)
    return RoadGraph.from_polylines([r[0] for r in rows], [r[1] for r in rows],
                                    line_style=[r[2] for r in rows],
                                    line_colour=[r[3] for r in rows])


def render(scenes, ego_y=0.0, cameras=(CAMERA,), config=RasterConfig(), rng=None, step=0):
    """Frames (len(scenes), cameras, H, W, 3) with the ego's rear axle at (0, ego_y), yaw 0."""
    bank = pack_scenes(list(scenes))
    count = len(scenes)
    ego = np.zeros((count, 6))
    ego[:, 1] = ego_y
    return Rasterizer(scenes, config).render(bank, np.arange(count), np.full(count, step), ego,
                                             list(cameras), rng=rng)


def changed(a, b):
    return np.any(a != b, axis=-1)


def test_road_below_and_sky_above():
    img = render([scene_with([AWAY], roads=two_lane_road())])[0, 0]
    look = canonical_appearance(RasterConfig(), 1)
    road = look.ground[0, Ground.ROAD]
    # Bottom centre is road (fog is negligible 3 m ahead), left of the centre line.
    patch = img[118:, 96:120].reshape(-1, 3).astype(float)
    assert np.abs(patch - road).max() < 4
    # The top rows are sky: blue above the horizon haze.
    sky = img[:10].reshape(-1, 3).astype(int)
    assert np.all(sky[:, 2] > sky[:, 0] + 30)
    # Beyond the kerbs, left and right of the road further ahead, the ground is off-road green.
    offroad = look.ground[0, Ground.OFFROAD]
    side = img[80:100, :10].reshape(-1, 3).astype(float)
    assert np.all(side[:, 1] > side[:, 0]) and np.abs(side.mean(0) - offroad).max() < 40


def test_lane_line_where_geometry_says_and_ego_shift_moves_it_right():
    scene = scene_with([AWAY], roads=two_lane_road())
    cols = []
    for ego_y in (0.0, 1.0):
        img = render([scene], ego_y=ego_y)[0, 0]
        # The line's centre 10 m ahead of the rear axle, in base_link (the ego moved left).
        uv, _ = CAMERA.project(np.array([[10.0, -ego_y, 0.0]]))
        u, v = uv[0]
        row = img[int(round(v))].astype(int)
        white = np.nonzero(row.min(axis=1) > 200)[0]
        assert len(white) > 0 and abs(white.mean() - u) < 1.5
        cols.append(white.mean())
    # Moving the ego to the left puts the line further right in the image.
    assert cols[1] > cols[0] + 10


@pytest.mark.parametrize('near_first', [True, False])
def test_vehicle_ahead_in_centre_and_nearer_one_occludes_it(near_first):
    near, far = (8.0, 0.3, 0.0, 4.5, 1.9), (15.0, 0.0, 0.0, 4.5, 1.9)

    def scene(n, f):
        return scene_with([n, f] if near_first else [f, n], roads=two_lane_road())

    config = RasterConfig(vehicle_rgb=(200, 40, 40, 40, 40, 200))   # agent 1 red, agent 2 blue
    empty, far_only, near_only, both = render(
        [scene(AWAY, AWAY), scene(AWAY, far), scene(near, AWAY), scene(near, far)],
        config=config)[:, 0]
    far_mask, near_mask = changed(far_only, empty), changed(near_only, empty)
    # The box 15 m ahead covers the road in the centre columns.
    columns = np.nonzero(far_mask.any(0))[0]
    assert far_mask.sum() > 50 and abs(columns.mean() - (CAMERA.width_px - 1) / 2) < 6
    # The nearer box hides part of the far one, whatever order the agents come in.
    overlap = far_mask & near_mask
    assert overlap.sum() > 20
    assert np.array_equal(both[near_mask], near_only[near_mask])
    assert np.array_equal(both[far_mask & ~near_mask], far_only[far_mask & ~near_mask])


def test_geometry_behind_the_camera_is_not_drawn():
    behind = [(np.array([[-40.0, 0.8], [-3.0, 0.8]]), RoadType.ROAD_LINE, LineStyle.SOLID,
               LineColour.YELLOW),
              (np.array([[-8.0, -3.0], [-8.0, 3.0], [-6.0, 3.0], [-6.0, -3.0]]),
               RoadType.CROSSWALK, 0, 0),
              (np.array([[-5.0, -3.0]]), RoadType.STOP_SIGN, 0, 0)]
    plain = scene_with([AWAY], roads=two_lane_road())
    cluttered = scene_with([(-9.0, 0.0, 0.0, 12.0, 2.5)], roads=two_lane_road(behind))
    a, b = render([plain, cluttered])[:, 0]
    assert np.array_equal(a, b)
    # Lanes, kerbs and the centre line cross the camera plane: what they leave in the image lies
    # below the horizon; above it every row is one sky colour.
    horizon = int(CAMERA.project(np.array([[1e6, 0.0, CAMERA.z_m]]))[0][0, 1])
    assert np.all(a[:horizon] == a[:horizon, :1])


def test_deterministic_and_randomised_only_with_a_generator():
    scene = scene_with([(15.0, 0.0, 0.0, 4.5, 1.9)], roads=two_lane_road())
    first, again = render([scene])[0, 0], render([scene])[0, 0]
    assert np.array_equal(first, again)
    seeded = [render([scene], rng=np.random.default_rng(seed))[0, 0] for seed in (1, 1, 2)]
    assert np.array_equal(seeded[0], seeded[1])
    assert not np.array_equal(seeded[0], first) and not np.array_equal(seeded[0], seeded[2])


def test_batch_rig_and_rear_camera():
    scenes = [scene_with([(-15.0, 0.0, 0.0, 4.5, 1.9)], roads=two_lane_road()),
              scene_with([AWAY], roads=two_lane_road())]
    rear = dataclasses.replace(CAMERA, name='rear', x_m=-1.0, yaw_rad=math.pi)
    frames = render(scenes, cameras=(CAMERA, rear))
    assert frames.shape == (2, 2, CAMERA.height_px, CAMERA.width_px, 3)
    assert frames.dtype == np.uint8
    # The car behind shows in the rear camera only; batching changes nothing per frame.
    assert np.array_equal(frames[0, 0], frames[1, 0])
    assert changed(frames[0, 1], frames[1, 1]).sum() > 50
    alone = render(scenes[:1], cameras=(CAMERA, rear))
    assert np.array_equal(alone[0], frames[0])
    assert isinstance(Rasterizer(), Renderer)


@pytest.mark.parametrize('state, lit', [(LightState.STOP, 0), (LightState.GO, 1)])
def test_traffic_light_shows_its_state(state, lit):
    roads = two_lane_road()
    lights = TrafficLights(lanes=np.array([1], np.int64),
                           states=np.full((1, 91), state, np.int8),
                           stop_points=np.array([[20.0, 1.75]], np.float32))
    scene = dataclasses.replace(scene_with([AWAY], roads=roads), lights=lights)
    img = render([scene])[0, 0].astype(int)
    red = (img[..., 0] > 200) & (img[..., 1] < 80) & (img[..., 2] < 80)
    green = (img[..., 1] > 180) & (img[..., 0] < 80) & (img[..., 2] < 130)
    assert (red.sum() > 0) == (lit == 0) and (green.sum() > 0) == (lit == 1)


def test_intrinsics_follow_the_field_of_view_and_camera_info():
    spec = CameraSpec(width_px=512, height_px=320, hfov_deg=100.0, pitch_rad=0.0)
    k = spec.intrinsics()
    f = 256.0 / math.tan(math.radians(50.0))
    assert np.allclose(k, [[f, 0, 255.5], [0, f, 159.5], [0, 0, 1]])
    # A point on the edge of the field of view projects onto the image's outer pixel edge.
    edge = np.array([[spec.x_m + 10.0, 10.0 * math.tan(math.radians(50.0)), spec.z_m]])
    uv, depth = spec.project(edge)
    assert np.allclose(uv, [[-0.5, 159.5]]) and np.allclose(depth, 10.0)
    info = camera_info(spec)
    assert info.frame_id == 'front_optical' and info.distortion_model == 'plumb_bob'
    assert (info.width, info.height) == (512, 320) and not info.d.any()
    assert np.allclose(info.k, k.ravel()) and np.allclose(info.r, np.eye(3).ravel())
    assert np.allclose(info.p.reshape(3, 4), np.hstack([k, np.zeros((3, 1))]))
    with pytest.raises(ValueError, match='image size'):
        check_rig([spec, CAMERA])


def test_unknown_scene_and_bad_step_fail_clearly():
    scene = scene_with([AWAY], roads=two_lane_road())
    bank = pack_scenes([scene])
    with pytest.raises(KeyError, match='add_scenes'):
        Rasterizer().render(bank, [0], [0], np.zeros((1, 3)), [CAMERA])
    with pytest.raises(ValueError, match='log step'):
        Rasterizer([scene]).render(bank, [0], [500], np.zeros((1, 3)), [CAMERA])


def test_ground_texture_is_fixed_in_the_map_and_off_by_default():
    scene = scene_with([AWAY], roads=two_lane_road())
    bank, renderer = pack_scenes([scene]), Rasterizer([scene])
    textured = dataclasses.replace(CAMERA, ground_texture=0.3)

    def frame(x, camera=textured):
        ego = np.zeros((1, 6))
        ego[0, 0] = x
        return renderer.render(bank, np.zeros(1, np.int64), np.zeros(1, np.int64), ego,
                               [camera])[0, 0].astype(float)

    flat, here, on = frame(0.0, CAMERA), frame(0.0), frame(1.0)
    # The default camera draws flat ground: the lane's road patch is one colour.
    assert flat[100:, 96:120].std(axis=(0, 1)).max() < 1.0
    # The texture changes the ground only: the sky rows are those of the flat frame.
    assert np.array_equal(here[:20], flat[:20])
    assert here[100:, 96:120].std(axis=(0, 1)).min() > 5.0
    # A point on the road keeps its brightness as the car drives 1 m towards it, while the
    # pixel it was drawn at now shows another part of the road.
    xs, ys = np.meshgrid(np.linspace(6.0, 9.0, 7), np.r_[np.linspace(-1.5, -0.4, 4),
                                                         np.linspace(0.4, 1.5, 4)])
    points = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])

    def brightness(img, pts):
        uv, _ = textured.project(pts)
        u, v = np.rint(uv).astype(int).T
        return img[v, u].sum(-1)

    matched = np.abs(brightness(here, points) - brightness(on, points - (1.0, 0.0, 0.0))).mean()
    unmatched = np.abs(brightness(here, points) - brightness(on, points)).mean()
    assert matched < 0.35 * unmatched, (matched, unmatched)
    # The texture tiles the map every texture_tile_cells x texture_cell_m (64 m).
    assert np.abs(frame(64.0) - here).mean() < 0.05


def test_ground_texture_outside_its_range_is_refused():
    with pytest.raises(ValueError, match='ground_texture'):
        CameraSpec(ground_texture=1.5)
    with pytest.raises(ValueError, match='texture_tile_cells'):
        RasterConfig(texture_tile_cells=100)
