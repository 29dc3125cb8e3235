# The K copies of one vectorised step, in copy order (steps[k].copy == k).
# One message per step keeps the K copies together and costs one delivery, not K.

std_msgs/Header header
Step[] steps
