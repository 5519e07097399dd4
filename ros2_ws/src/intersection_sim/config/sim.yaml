# Parameters of sim_node with their defaults (tests/test_config.py keeps them in step with
# the declarations in intersection_sim/nodes/sim_node.py). Use with
#   ros2 run intersection_sim sim_node --ros-args --params-file sim.yaml
# `/**` applies the file to the node under any name and namespace (-r __ns:=/car1).
/**:
  ros__parameters:
    mode: lockstep            # lockstep or realtime
    rate_hz: 10.0             # Hz, decision rate; realtime ticks this often
    time_scale: 1.0           # simulated s per wall-clock s (realtime); the decision period
                              # is time_scale / rate_hz s of simulated time, 0.1 s here
    planner_wait_s: 10.0      # s, realtime: wait this long for a planner before episode 0
    layouts: A                # comma-separated layouts drawn per episode (A, B, C, ...)
    min_vehicles: 3           # fewest oncoming vehicles
    max_vehicles: 5           # most oncoming vehicles
    seed: 0                   # seed of episode 0; episode i uses seed + i
    num_episodes: 0           # episodes to run, 0 = forever
    lockstep_resend_s: 1.0    # s, lockstep (and realtime before the first answer of
                              # episode 0): republish the state when no command came
    results_path: ''          # append one JSON line per finished episode ('' = off)
    exit_on_finish: true      # shut the node down after the last episode
    bag_path: ''              # record the run into this new rosbag2 MCAP bag directory ('' = off)
