# The route planner's navigation command at header.stamp (what LTF's command input is): which way
# the route goes about 40 m ahead. Stamped so a consumer can pair it with the camera frames and
# odometry of the same instant.

uint8 LEFT=0
uint8 STRAIGHT=1
uint8 RIGHT=2

std_msgs/Header header
uint8 command           # one of LEFT, STRAIGHT, RIGHT
