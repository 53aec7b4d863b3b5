# The teacher's answer for one state of a LabelStates batch: the fields of a LabelState response.

uint8 STATUS_OK=0
uint8 STATUS_UNKNOWN_SCENE=1   # the state's scene_id is not loaded by the labeller
uint8 STATUS_INVALID_REQUEST=2 # a bad field (named in message), or beyond the log without allow_partial
uint8 STATUS_ERROR=3           # the labeller failed; see message

uint8 status
string message           # empty on success, otherwise why
WaypointPlan plan        # teacher plan at the batch's waypoint_times (frame base_link at the state)
bool[] valid             # per waypoint: the teacher reached it before the log ended
ActionDistribution action  # teacher's action distribution at the state itself
