# State of one non-ego traffic participant at the scene time of the enclosing message.
# Pose is the bounding-box centre in the frame of the enclosing header (normally `map`).

uint8 TYPE_UNKNOWN=0
uint8 TYPE_VEHICLE=1
uint8 TYPE_PEDESTRIAN=2
uint8 TYPE_CYCLIST=3

int64 id                # stable track id within the scene
uint8 type              # one of TYPE_*
bool valid              # false: the agent is not present at this time (all other fields undefined)
float64 x               # m, box centre
float64 y               # m, box centre
float64 yaw             # rad, box heading
float64 vx              # m/s, velocity in the header frame
float64 vy              # m/s
float32 length          # m
float32 width           # m
float32 height          # m, 0 where unknown
