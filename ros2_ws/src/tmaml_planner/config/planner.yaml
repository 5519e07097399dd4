# Parameters of planner_node with their defaults (tests/test_config.py keeps them in step
# with the declarations in tmaml_planner/nodes/planner_node.py). Use with
#   ros2 run tmaml_planner planner_node --ros-args --params-file planner.yaml
# `/**` applies the file to the node under any name and namespace (-r __ns:=/car1).
/**:
  ros__parameters:
    policy: t_maml_ddpg_gated # 'rule_based', 'rule_tuned', a shipped checkpoint name, or a .pt path
    max_state_age_s: 0.5      # s, a state older than this (stamp vs clock) gets a fallback
    max_state_lead_s: 0.5     # s, a state stamped further ahead of the clock gets a fallback
    torch_threads: 1          # torch intra-op threads (1 avoids contention on small machines)
    safety_gate: true         # run every policy command through the safety gate
    gate_margin_before_s: 1.0 # s, the gate keeps the ego clear of a zone this long before a vehicle enters it
    gate_margin_after_s: 0.5  # s, ... and out of it until this long after the vehicle has left
    gate_as_trained: true     # a gate-trained policy runs behind its training margins instead
