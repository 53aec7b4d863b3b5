cmake_minimum_required(VERSION 3.16)
project(opted_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/AgentState.msg"
  "msg/EgoState.msg"
  "msg/SceneState.msg"
  "msg/Waypoint.msg"
  "msg/WaypointPlan.msg"
  "msg/ControlCommand.msg"
  "msg/ActionDistribution.msg"
  "msg/NavigationCommand.msg"
  "msg/SteeringReport.msg"
  "msg/EpisodeStatus.msg"
  "msg/StudentSample.msg"
  "msg/TrackedObject.msg"
  "msg/TrackedObjects.msg"
  "msg/StateLabel.msg"
  "msg/DecoderWeights.msg"
  "srv/LabelState.srv"
  "srv/LabelStates.srv"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
