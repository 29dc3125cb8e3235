# The K actions answering one StepBatch, in copy order.

std_msgs/Header header
Action[] actions
