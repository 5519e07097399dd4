# Longitudinal acceleration command for the ego, answering one TrafficState.

uint8 SOURCE_POLICY=0      # computed by the policy from valid input
uint8 SOURCE_FALLBACK=1    # comfortable stop because the input was not usable

std_msgs/Header header     # echoes the stamp and frame_id of the TrafficState answered
uint32 step                # step of the TrafficState answered
uint32 episode_id          # episode of the TrafficState answered
float64 acceleration       # m/s^2, in [-6, 3]
uint8 source               # SOURCE_*
string policy              # name of the policy that produced the command
string reason              # why a fallback was used; empty for SOURCE_POLICY
