# Start and end of an episode, published by the simulator.

uint8 OUTCOME_STARTED=0
uint8 OUTCOME_PASSED=1
uint8 OUTCOME_COLLISION=2
uint8 OUTCOME_TIMEOUT=3

std_msgs/Header header
uint32 episode_id
uint64 seed                # the seed that reproduces the episode
uint8 outcome              # OUTCOME_*
string layout
uint8 num_vehicles         # environmental vehicles at reset
string policy              # policy named by the commands applied (last one seen)

# Metrics, final values when outcome != OUTCOME_STARTED, zero otherwise.
uint32 steps               # decision steps taken
float64 duration           # s of simulated time
float64 episode_return     # sum of rewards
float64 min_ttc            # s, smallest time-to-collision seen (inf: no vehicle was ever
                           # on a collision course; JSON files write "inf")
float64 max_abs_jerk       # m/s^3
uint32 fallback_steps      # steps driven by a comfortable stop: no command came in time, a
                           # refused command, or the planner's own fallback
uint32 rejected_commands   # commands refused for their value (non-finite or out-of-range
                           # acceleration), whatever step they named
uint32 duplicate_commands  # commands ignored: their step already had one (the first decides)
uint32 late_commands       # commands ignored: their step was driven without them (they came
                           # after the tick), or a fallback answering a superseded state copy
uint32 mismatched_commands # commands ignored: a step not reached yet, or another episode
uint32 vetoes              # steps driven by a command the planner's safety gate changed
                           # (its reason starts with "gate: ")
