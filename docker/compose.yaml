# Simulator and planner as two containers of the same image on the host network.
# From the repository root:  docker compose -f docker/compose.yaml up --build
x-common: &common
  image: tmaml:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  network_mode: host
  # Fast DDS uses shared memory between processes it sees on the same host.
  ipc: host
  environment:
    ROS_DOMAIN_ID: ${ROS_DOMAIN_ID:-0}

services:
  sim:
    <<: *common
    command: ros2 run intersection_sim sim_node --ros-args -p mode:=realtime
  planner:
    <<: *common
    depends_on: [sim]
    command: ros2 run tmaml_planner planner_node
