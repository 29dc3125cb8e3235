# An action for one task copy, answering the Step with the same (copy, episode, step).
# Used for the policy's proposal a_t and for the action the shield lets through.

uint32 copy
uint64 episode
uint32 step
float64[] action         # discrete: one value, the action index; continuous: action_dim values
