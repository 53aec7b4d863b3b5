# Low-level command to the ego vehicle model, held from header.stamp for one control period.

uint8 STATUS_OK=0
uint8 STATUS_FALLBACK=1  # the controller failed and this is its safe fallback command
uint8 STATUS_REJECTED=2  # the plan was refused (malformed, non-finite, no state at its stamp):
                         # this is the safe command (brake, keep the wheel)

std_msgs/Header header
float64 acceleration    # m/s^2, longitudinal
float64 steering_angle  # rad, front-wheel angle, positive turns left
uint8 status            # one of STATUS_*
