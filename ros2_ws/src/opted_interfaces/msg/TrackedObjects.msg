# The objects a perception stack tracks at header.stamp (the time they were observed, sim time),
# in header.frame_id (`map`, the scene frame of SceneState). The ego vehicle is not among them.

std_msgs/Header header
TrackedObject[] objects
