# All tracked objects at one camera frame.

std_msgs/Header header   # stamp of the camera frame; frame_id = camera optical frame
ObjectState[] objects
