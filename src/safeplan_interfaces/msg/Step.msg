# One environment step of one task copy: the state s_t the policy and the shield act on
# (Algorithm 1). Published by the sim, inside a StepBatch.

std_msgs/Header header   # stamp: when the sim produced s_t
uint32 copy              # which of the K vectorised task copies (0 for a single robot)
uint64 episode           # episode id, unique per copy within a run
uint32 step              # t: 0 right after a reset
float64 reward           # r_{t-1}: the reward of the transition into s_t (0 at t = 0)
float64 cost             # c_t in [0, 1]; s_t is dangerous when cost >= the shield's danger_threshold
bool terminated          # s_t is terminal (failure or goal): do not bootstrap from it
bool truncated           # the episode was cut by its time limit at s_t: bootstrap from it
float64[] feature        # b_t: the safety feature the shield clusters (feature_dim values)
float64[] observation    # the policy's observation of s_t
