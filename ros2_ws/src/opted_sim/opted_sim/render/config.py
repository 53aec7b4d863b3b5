"""RasterConfig: every setting of the camera rasterizer (scene geometry, look, randomisation).

Flat scalar and tuple fields only, so the same dataclass feeds the command line and the ROS
parameters (`opted_common.ros.params.declare_config`). Colours are sRGB 0..255 triples.
"""
from __future__ import annotations

from dataclasses import dataclass, field

RGB = tuple[int, int, int]


def _rgb(default: RGB, doc: str):
    return field(default=default, metadata={'doc': f'sRGB 0..255, {doc}'})


@dataclass(frozen=True)
class RasterConfig:
    """Rasterizer settings. Distances in m, angles in rad, colours sRGB 0..255; the random_*
    fields shape the looks drawn when render() gets a Generator."""

    # ----------------------------------------------------------------- scene geometry
    lane_half_width_m: float = field(default=1.75, metadata={
        'doc': 'm, road surface drawn each side of a lane centreline (half a 3.5 m lane)'})
    road_fill_max_m: float = field(default=5.0, metadata={
        'doc': 'm, the road surface of a lane extends sideways to a road edge found within this '
               'distance of its centreline (shoulders, parking strips)'})
    lane_join_max_m: float = field(default=8.0, metadata={
        'doc': 'm, parallel lanes (either direction) closer than this share the road surface '
               'between them, unless a road edge lies nearer'})
    ground_segment_max_m: float = field(default=5.0, metadata={
        'doc': 'm, longest ground strip segment (where the road-edge fill is sampled)'})
    simplify_tolerance_m: float = field(default=0.05, metadata={
        'doc': 'm, polylines are simplified to this deviation before triangulation'})
    line_width_m: float = field(default=0.15, metadata={'doc': 'm, painted line width'})
    double_line_gap_m: float = field(default=0.12, metadata={
        'doc': 'm, gap between the two lines of a double solid line'})
    dash_m: float = field(default=3.0, metadata={'doc': 'm, dash length of a broken line'})
    dash_gap_m: float = field(default=6.0, metadata={'doc': 'm, gap between dashes'})
    unknown_line_broken: bool = field(default=True, metadata={
        'doc': 'road lines of unknown style are drawn broken (else solid)'})
    unknown_line_yellow: bool = field(default=False, metadata={
        'doc': 'road lines of unknown colour are drawn yellow (else white)'})
    kerb_width_m: float = field(default=0.3, metadata={'doc': 'm, kerb band along a road edge'})
    crosswalk_stripe_m: float = field(default=0.5, metadata={
        'doc': 'm, width of a crosswalk stripe and of the gap between stripes'})
    stop_line_depth_m: float = field(default=0.4, metadata={
        'doc': 'm, stop line extent along the lane'})
    stop_sign_lane_radius_m: float = field(default=8.0, metadata={
        'doc': 'm, lanes ending this close to a stop sign (with the sign on their right) get a '
               'stop line'})
    light_ahead_m: float = field(default=12.0, metadata={
        'doc': 'm, a signal head stands this far beyond its stop point along the lane (far-side '
               'mounting, so it stays in view while waiting at the line)'})
    light_bottom_m: float = field(default=3.0, metadata={'doc': 'm, signal head lower edge'})
    light_size_m: tuple[float, float, float] = field(default=(0.4, 0.6, 1.2), metadata={
        'doc': 'm, signal head extent along the lane, across it, and height'})
    vehicle_height_m: float = field(default=1.6, metadata={
        'doc': 'm, vehicle height where the source does not know it'})
    pedestrian_height_m: float = field(default=1.75, metadata={'doc': 'm, default height'})
    cyclist_height_m: float = field(default=1.7, metadata={'doc': 'm, default height'})
    vehicle_profile: tuple[float, float, float, float] = field(
        default=(0.25, 0.6, 0.55, 0.9), metadata={
            'doc': 'vehicle shape as fractions of its box: top of the dark under-body (wheels) '
                   'and bottom of the glass cabin (of the height), cabin length and width'})
    max_distance_m: float = field(default=100.0, metadata={
        'doc': 'm, geometry farther than this from the camera is not drawn (fog hides the cut)'})
    texture_cell_m: float = field(default=0.25, metadata={
        'doc': 'm, finest cell of the world-anchored ground texture (CameraSpec.ground_texture)'})
    texture_octaves: int = field(default=5, metadata={
        'doc': 'octaves of value noise summed into the ground texture, cell sizes doubling from '
               'texture_cell_m (5: patches from 0.25 m to 4 m)'})
    texture_tile_cells: int = field(default=256, metadata={
        'doc': 'cells along each side of the texture tile repeated over the map (a power of 2; '
               '256 x 0.25 m = 64 m)'})
    texture_seed: int = field(default=1, metadata={'doc': 'seed of the ground texture'})
    # ----------------------------------------------------------------- canonical look
    sky_horizon_rgb: RGB = _rgb((205, 215, 228), 'sky at the horizon and the haze of distance')
    sky_zenith_rgb: RGB = _rgb((95, 140, 205), 'sky overhead')
    offroad_rgb: RGB = _rgb((96, 108, 72), 'ground outside the road')
    road_rgb: RGB = _rgb((78, 78, 82), 'road surface')
    driveway_rgb: RGB = _rgb((118, 114, 106), 'driveways')
    kerb_rgb: RGB = _rgb((178, 176, 170), 'kerb band')
    speed_bump_rgb: RGB = _rgb((196, 170, 60), 'speed bumps')
    crosswalk_rgb: RGB = _rgb((228, 228, 222), 'crosswalk stripes')
    line_white_rgb: RGB = _rgb((232, 232, 226), 'white lines and stop lines')
    line_yellow_rgb: RGB = _rgb((226, 182, 42), 'yellow lines')
    underbody_rgb: RGB = _rgb((28, 28, 30), 'vehicle under-body and wheels')
    tail_light_rgb: RGB = _rgb((150, 22, 26), 'vehicle tail lights')
    glass_rgb: RGB = _rgb((38, 48, 60), 'vehicle cabins')
    pedestrian_rgb: RGB = _rgb((170, 70, 60), 'pedestrians')
    cyclist_rgb: RGB = _rgb((60, 100, 170), 'cyclists')
    unknown_agent_rgb: RGB = _rgb((150, 120, 170), 'agents of unknown type')
    pole_rgb: RGB = _rgb((105, 105, 108), 'sign posts')
    stop_sign_rgb: RGB = _rgb((200, 30, 36), 'stop sign panels')
    light_unknown_rgb: RGB = _rgb((45, 45, 45), 'signal head, state unknown')
    light_stop_rgb: RGB = _rgb((255, 25, 25), 'signal head, stop')
    light_caution_rgb: RGB = _rgb((255, 190, 0), 'signal head, caution')
    light_go_rgb: RGB = _rgb((20, 230, 90), 'signal head, go')
    vehicle_rgb: tuple[int, ...] = field(default=(
        200, 200, 204, 30, 30, 34, 150, 152, 158, 160, 30, 30, 30, 60, 140, 230, 230, 232,
        90, 90, 96, 40, 100, 60), metadata={'doc': 'vehicle paint palette, flattened RGB triples'})
    sun_azimuth_rad: float = field(default=2.4, metadata={'doc': 'rad, sun heading in map'})
    sun_elevation_rad: float = field(default=0.8, metadata={'doc': 'rad, sun above the horizon'})
    ambient: float = field(default=0.55, metadata={
        'doc': 'light on a face turned away from the sun'})
    diffuse: float = field(default=0.5, metadata={'doc': 'added light on a face facing the sun'})
    fog_distance_m: float = field(default=250.0, metadata={
        'doc': 'm, depth at which 63 % of a colour has faded into the horizon haze'})
    # ----------------------------------------------------------------- randomisation (render rng)
    random_colour_jitter: float = field(default=0.12, metadata={
        'doc': 'relative, each material colour channel scaled by U(1 - j, 1 + j)'})
    random_brightness: float = field(default=0.3, metadata={
        'doc': 'relative, the whole image scaled by U(1 - b, 1 + b)'})
    random_white_balance: float = field(default=0.06, metadata={
        'doc': 'relative, per-channel gain U(1 - w, 1 + w)'})
    random_sun_strength: float = field(default=0.4, metadata={
        'doc': 'relative, the diffuse sunlight scaled by U(1 - s, 1 + s)'})
    random_sun_elevation_rad: tuple[float, float] = field(default=(0.15, 1.3), metadata={
        'doc': 'rad, sun elevation drawn uniformly in this range (azimuth uniform)'})
    random_fog_distance_m: tuple[float, float] = field(default=(90.0, 800.0), metadata={
        'doc': 'm, fog distance drawn log-uniformly in this range'})
    random_noise_std: float = field(default=6.0, metadata={
        'doc': 'sRGB levels, per-pixel Gaussian noise with a std drawn in U(0, this)'})
    noise_seed: int = field(default=0, metadata={
        'doc': 'seed of the fixed noise texture that randomised frames sample at random offsets'})

    def __post_init__(self):
        if len(self.vehicle_rgb) % 3 or not self.vehicle_rgb:
            raise ValueError('RasterConfig.vehicle_rgb must hold whole RGB triples')
        if self.dash_m <= 0 or self.dash_gap_m < 0:
            raise ValueError('RasterConfig: dash_m must be positive and dash_gap_m >= 0')
        tile = self.texture_tile_cells
        if tile < 4 or tile & (tile - 1) or self.texture_cell_m <= 0 or \
                not 1 <= self.texture_octaves <= tile.bit_length() - 2:
            raise ValueError('RasterConfig: texture_tile_cells must be a power of 2 >= 4, '
                             'texture_cell_m positive and texture_octaves in 1..log2(tile) - 1')
        if self.max_distance_m <= 0 or self.fog_distance_m <= 0:
            raise ValueError('RasterConfig: max_distance_m and fog_distance_m must be positive')
