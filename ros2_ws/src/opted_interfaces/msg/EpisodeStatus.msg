# What happened to the simulated ego at header.stamp (published with every state of an episode).
# Episodes never end on an infraction (the ego drives on through it); they end with the log.

uint8 COLLISION_NONE=0
uint8 COLLISION_FRONT=1    # an actor touches the ego's front bumper (at fault)
uint8 COLLISION_REAR=2     # an actor touches the ego's rear bumper (not at fault)
uint8 COLLISION_LATERAL=3  # an actor touches the ego's side (at fault)

std_msgs/Header header     # sim time of the state, frame `map`
string scene_id
uint32 step                # log step at 10 Hz (0 = the episode's first state)
uint8 collision            # one of COLLISION_*
bool at_fault              # collision is FRONT or LATERAL
bool offroad               # the ego box is off the drivable area
bool done                  # the log ends at this state: no further command is taken
