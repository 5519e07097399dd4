# Training configuration: every key of tmaml_planner.learning.sim_training.TrainConfig with its default
# (tests/test_train_config.py keeps this file equal to the code). Copy it, edit it, and run
#   ros2 run tmaml_planner train --config my_train.yaml --algorithm t_maml_ddpg --seed 0
# Flags override the file, one per key: --episodes 40, --maml.first-order, --ddpg.hidden 64 64
# (`train --help` lists them all).
algorithm: t_ddpg           # ddpg | t_ddpg | t_maml_ddpg
k: 0                        # frames per state; 0 = the algorithm's default (ddpg 1, others 4)
episodes: 2000              # training budget; MAML's support and query episodes count
seed: 0                     # networks, exploration and training scenarios
warmup_steps: 2000          # warm-up actions (warmup_policy) for this many environment steps
warmup_policy: uniform      # uniform (random actions) or rule_tuned / rule_based (rule demonstrations)
updates_per_step: 0.25      # gradient updates per collected environment step
replay_size: 300000         # transitions
parallel_episodes: 4        # episodes collected side by side between updates
eval_every: 20              # training episodes between deterministic tests
test_bank_size: 10          # scenarios of the held-out test bank
checkpoint_every: 100       # training episodes between resumable checkpoints
torch_threads: 1
flush_denormal: false       # true: flush subnormal floats to zero (faster Adam; see TrainConfig)
stable_slots: false         # true: a vehicle keeps its slot across the frames of a state
reward: paper               # paper | product (time under a speed limit, see reward.PRODUCT_REWARD)
reward_scale: 1.0           # rewards x this in the replay (0.01: returns of order one)
action_repeat: 1            # N: each training decision held N periods (with ddpg.gamma per decision)
yield_share: null           # [lo, hi]: each episode's share of yielding drivers drawn from it
train_gate: false           # true: train (and test) behind the safety gate; the replay keeps the proposals
train_tasks: 0              # N > 0: train on the first N tasks of intersection_sim.tasks' train set
ddpg:
  hidden: [128, 128]
  activation: relu
  actor_lr: 0.0003
  critic_lr: 0.0003
  gamma: 0.99
  tau: 0.005
  batch_size: 128
  exploration_noise: 0.1    # Gaussian std, fraction of the action range
  exploration_correlation_s: 0.0  # s; > 0: Ornstein-Uhlenbeck noise over that time, 0: white
  policy_frequency: 1       # actor update every this many critic updates (TD3: 2)
  saturation_penalty: 1.0   # on the actor's pre-tanh output beyond the margin
  saturation_margin: 2.0
  td3: false                # TD3's base: twin critics, target smoothing, delayed targets
  target_noise: 0.2         # TD3's target smoothing std, fraction of the half range
  target_noise_clip: 0.5    # ... clipped to this fraction of the half range
maml:
  inner_lr: 0.05
  first_order: false
  tasks_per_meta_update: 2
  matched_updates: true
  task_states: 64
  adaptation: shared_critic # shared_critic | task_critic (a critic fitted on the task's support)
  critic_fit_steps: 10      # Adam steps of a task critic's fit (task_critic)
  critic_fit_lr: 0.001
  task_bank: 64             # tasks the meta-batches are drawn from (task_critic)
  unadapted_weight: 0.0     # the unadapted actor's own query loss in the meta-loss (0: MAML's)
gate:                       # the gate trained behind (train_gate); default: the planner node's
  margin_before: 1.0        # s clear of a zone before a vehicle enters it
  margin_after: 0.5         # s after the vehicle has left it
  speed_cap: 10.0           # m/s while a conflict is pending
  clear_accel: 3.0          # m/s^2 towards the cap when the ego must clear a zone
  max_brake: 6.0            # m/s^2, the hardest braking it plans with
  stop_margin: 1.0          # m between the ego's front and the zone where it stops
  min_speed: 0.5            # m/s; slower short of its zone is taken as waiting
  dt: 0.1                   # s, decision period
