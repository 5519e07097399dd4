# Snapshot of the intersection at one decision step, published by the simulator.

std_msgs/Header header     # stamp: time of the snapshot; frame_id: map
uint32 step                # decision step within the episode, 0 at reset
uint32 episode_id          # episode counter of the simulator run
string layout              # name of the intersection layout (A, B, C, ...)
float64 sim_time           # s since the start of the episode
VehicleState ego
VehicleState[] others      # environmental vehicles still in the scene
