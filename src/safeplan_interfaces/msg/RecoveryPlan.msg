# One multi-step recovery plan (beyond the paper: plan_horizon H > 1) a shield just stored in
# its PlanBuffer, shared with every other shield on the fleet plan topic (<fleet_topic>_plans).

uint64 source            # the sending shield's id, so it skips its own plans
float64 plan_return      # the sum of the plan's rewards, the score plans are ranked by
uint32 length            # L: the plan's number of actions, 1..H
float64[] start_feature  # b at the plan's first step (feature_dim values)
float64[] actions        # L x action_dim, row-major: the executed actions in order
