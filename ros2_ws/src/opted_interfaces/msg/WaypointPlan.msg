# A planned trajectory as timed waypoints. header.frame_id is `base_link` at header.stamp
# (the ego pose when the plan was made); times strictly increase.
# nav_msgs/Path carries the same positions for visualisation; this message adds the times.

std_msgs/Header header
Waypoint[] waypoints
