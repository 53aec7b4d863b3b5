# What the student computed at one state, stamped like its plan: the backbone latent and the
# measurements its decoder read (the inputs the OPTED buffer caches per visited state) and the
# plan it made. The trainer pairs it by header.stamp with the SceneState and EpisodeStatus of
# the same state (which carry scene_id and step: the student itself sees only its sensors).

std_msgs/Header header   # stamp of the observation (the state's sim time), frame base_link
float32[] latent         # backbone output (frozen during OPTED; the decoder's input)
float64 speed            # m/s, as the decoder read it (odometry twist.linear.x)
float64 acceleration     # m/s^2, as the decoder read it (acceleration accel.linear.x)
uint8 command            # NavigationCommand.command the decoder read
WaypointPlan plan        # the plan published for this observation (frame base_link)
