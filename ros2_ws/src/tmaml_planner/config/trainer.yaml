# Parameters of trainer_node with their defaults (tests/test_config.py keeps them in
# step with the declarations in tmaml_planner/nodes/trainer_node.py). Use with
#   ros2 run tmaml_planner trainer_node --ros-args --params-file trainer.yaml \
#     -p 'bags:=[runs/bag_a, runs/bag_b]'
# `/**` applies the file to the node under any name and namespace (-r __ns:=/car1).
/**:
  ros__parameters:
    bags: []                  # bag directories (or .mcap files) to train on
    watch_dir: ''             # train on each new complete bag directory in this folder
    watch_period_s: 1.0       # seconds between two looks at watch_dir
    algorithm: t_ddpg         # ddpg, t_ddpg or t_maml_ddpg
    k: 0                      # frames per state; 0 = the algorithm default (ddpg 1, else 4)
    seed: 0                   # seed of networks and sampling
    train_config: ''          # YAML of TrainConfig keys (like config/train.yaml); '' = defaults
    torch_threads: 1          # torch intra-op threads
    bc_alpha: 0.0             # TD3+BC actor-loss weight (ddpg, t_ddpg); 0 = the DDPG loss
    updates_per_bag: 2000     # gradient updates per new bag in a round
    total_updates: 0          # stop training at this many updates in all (0 = no limit)
    updates_per_callback: 100 # updates between two progress messages
    output: bag_policy.pt     # policy checkpoint written after each round (the planner loads it)
    state_path: ''            # resumable state; '' = <output stem>.state.pt, resumed if present
    init_checkpoint: ''       # start from this policy or state when there is none to resume
    adapt_from: ''            # adapt this meta-trained train_state.pt (or networks.pt) to the bags
    adapt_steps: 1            # actor steps of each adaptation (adapt_from)
    exit_when_done: true      # exit once the bags are trained (no watch_dir) or total reached
