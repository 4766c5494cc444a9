# The k virtual keyframes that the multi-view prior made from one real observation of one object.

std_msgs/Header header
uint32 object_id
builtin_interfaces/Time source_stamp   # stamp of the real frame the prior was conditioned on
Keyframe[] views                       # is_virtual = true; poses relative to the object frame
