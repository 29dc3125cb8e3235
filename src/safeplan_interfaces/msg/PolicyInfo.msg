# What training needs about the policy's proposal for one copy at one step.

uint32 copy
uint64 episode
uint32 step
float64 log_prob         # log pi(a_t | s_t) of the proposed action, under the acting policy
float64 value            # V(s_t)
float64 cost_value       # V_c(s_t), the cost critic
uint32 policy_version    # the checkpoint epoch that acted, so a learner can tell which policy it was
