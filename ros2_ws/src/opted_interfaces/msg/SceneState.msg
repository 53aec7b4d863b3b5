# Everything the render-free simulator needs to place a policy at a state of a scene
# (state synchronisation, Lambda): which scene, which log step, the ego and every other agent.
# header.stamp is the simulation time of the state; header.frame_id is the scene frame (`map`).

std_msgs/Header header
string scene_id         # identifies the scene and ego-episode, e.g. "tfrecord-00000-of-01000_4#sdc"
uint32 step             # log time index at 10 Hz (0 = first logged step)
EgoState ego
AgentState[] agents
