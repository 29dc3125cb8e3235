# PolicyInfo for the K copies of one step, in copy order.

std_msgs/Header header
PolicyInfo[] infos
