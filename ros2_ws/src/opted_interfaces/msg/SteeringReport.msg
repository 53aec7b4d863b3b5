# The front-wheel steering angle the vehicle reports at header.stamp (a real car's CAN steering
# status; no standard message carries it). header.frame_id is `base_link`.

std_msgs/Header header
float64 steering_angle  # rad, front-wheel angle, positive turns left
