# The shield's decisions for the K copies of one step, in copy order.

std_msgs/Header header
Intervention[] interventions
