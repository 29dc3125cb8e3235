# One recovery tuple (b_t, a_t, r_t) a shield just stored in its safety buffer D
# (Algorithm 1, lines 12-13), shared with every other shield on the fleet topic.

uint64 source            # the sending shield's id, so it skips its own tuples
float64 reward           # r_t, the score candidates are ranked by (r_t + ... + r_{t+H-1} with rank_horizon H)
float64[] feature        # b_t (feature_dim values)
float64[] action         # a_t (action_dim values)
