# One traffic participant as a perception stack tracks it at the enclosing message's header.stamp,
# in its header frame (`map`). Defined here because no interface package installed with this
# project carries tracked objects (vision_msgs and autoware_perception_msgs are not among the
# ROS 2 Jazzy wheels it installs); the fields follow the usual tracked-object layout.

uint8 CLASS_UNKNOWN=0      # same numbering as AgentState.TYPE_*
uint8 CLASS_VEHICLE=1
uint8 CLASS_PEDESTRIAN=2
uint8 CLASS_CYCLIST=3

int64 track_id                        # stable over the track's life, unique within a message
uint8 classification                  # one of CLASS_*
float32 classification_probability    # in [0, 1]
geometry_msgs/PoseWithCovariance pose    # box centre and heading (rotation about z), header frame
geometry_msgs/TwistWithCovariance twist  # box-centre velocity in the object's own frame
                                         # (x along its heading, y to its left), as in Odometry
geometry_msgs/Vector3 dimensions      # m, box length (x), width (y), height (z, 0 where unknown)
