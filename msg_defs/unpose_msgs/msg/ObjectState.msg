# Everything a grasp planner needs about one tracked object, without knowing UnPose internals.

uint8 TRACKING_UNINITIALIZED=0   # seen in a mask, no model yet
uint8 TRACKING_INITIALIZING=1    # model being built from the first view
uint8 TRACKING_OK=2              # pose is tracked; safe to use
uint8 TRACKING_LOST=3            # tracking failed; pose is the last good one, do not grasp
uint8 TRACKING_RELOCALIZING=4    # re-registering after a loss

uint32 object_id                 # instance label of the object (mask value)
string object_frame_id           # tf frame of the object, e.g. unpose/object_1

geometry_msgs/PoseStamped pose   # T_camera_object, header.frame_id = camera optical frame
float64[36] covariance           # row-major 6x6 of pose, order (x y z rot_x rot_y rot_z), m^2/rad^2,
                                 # as geometry_msgs/PoseWithCovariance
bool has_world_pose              # true when a world frame is configured and known
geometry_msgs/PoseStamped pose_world   # T_world_object, valid when has_world_pose

uint8 tracking_state             # TRACKING_*
float32 confidence               # render-and-compare score in [0, 1]

geometry_msgs/Pose bbox_center   # oriented bounding box of the completed model, object frame
geometry_msgs/Vector3 bbox_size  # its side lengths, metres

uint32 model_version             # GaussianField.version this pose was estimated against
uint32 num_keyframes             # real + virtual keyframes in the model
