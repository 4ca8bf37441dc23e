cmake_minimum_required(VERSION 3.22)
project(piezo_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ReferenceBlock.msg"
  "msg/FeedForwardBlock.msg"
  "msg/TelemetryBlock.msg"
  "msg/BoucWenParams.msg"
  "msg/LinearModel.msg"
  "msg/NotchParams.msg"
  "msg/PIParams.msg"
  "msg/PiezoModel.msg"
  "msg/TrackingMetrics.msg"
  "msg/ExperimentSpec.msg"
  "msg/LoopSample.msg"
  "msg/BlockAck.msg"
  "msg/LearnedCorrection.msg"
  "msg/ModelCheck.msg"
  "srv/SetServo.srv"
  "srv/ResetLoop.srv"
  "action/RunExperiment.action"
  "action/Identify.action"
  "action/LearnReference.action"
  "action/CheckModel.action"
  DEPENDENCIES std_msgs builtin_interfaces
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
