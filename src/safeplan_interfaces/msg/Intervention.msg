# What the shield decided for one copy at one step, and why (Algorithm 2).

# reason
uint8 NOT_IN_DANGER=0    # c_t < c_hat: the shield is inactive
uint8 PROPOSED_KEPT=1    # a_t is in its cluster's candidate set A
uint8 REPLACED=2         # a_t is not in A: A's highest-reward action is executed
uint8 NO_CANDIDATE=3     # the buffer or the cluster is empty: a_t is executed
uint8 RELEASED=4         # beyond the paper (release_after / release_prob): a_t is let through
uint8 PLAN_STEP=5  # beyond the paper (plan_horizon > 1): step plan_step of stored plan plan_id

uint32 copy
uint64 episode
uint32 step
uint8 reason
int32 cluster            # the cluster of b_t consulted; -1 when none was
uint32 candidates        # |A|: stored recoveries in that cluster
float64[] proposed       # the policy's a_t
float64[] executed       # what the shield let through
int32 plan_id            # PLAN_STEP (plan_horizon > 1): the stored plan executed; -1 for every other reason
int32 plan_step          # PLAN_STEP: which of the plan's actions was executed (0 = the first); -1 otherwise
