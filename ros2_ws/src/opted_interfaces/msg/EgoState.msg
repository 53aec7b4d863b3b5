# Kinematic state of the controlled ego vehicle.
# Pose is that of base_link (the rear-axle centre, REP-105) in the frame named by the
# enclosing message's header (normally `map`, the per-scene ENU frame). Axes follow REP-103.

float64 x               # m
float64 y               # m
float64 yaw             # rad, counter-clockwise from the frame's +x axis, in (-pi, pi]
float64 speed           # m/s, signed longitudinal speed of the rear axle
float64 acceleration    # m/s^2, longitudinal
float64 steering_angle  # rad, front-wheel steering angle, positive turns left
float32 length          # m, bounding-box length
float32 width           # m, bounding-box width
float32 rear_overhang   # m, distance from the rear bumper to the rear axle
