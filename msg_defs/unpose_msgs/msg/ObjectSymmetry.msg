# Symmetries of one object's completed model, object frame (unpose/symmetries, transient local: the
# latest of every object). A pose T_camera_object * T_s shows the same shape as T_camera_object for every
# symmetry T_s, so a grasp planner may treat them as one. Tracking keeps its published pose on one branch
# among the symmetries whose colours agree too (look_alike): the pose never jumps between them.

uint32 object_id
uint32 model_version                   # the model version the symmetries were detected on
string kind                            # none | discrete | continuous

geometry_msgs/Transform[] transforms   # discrete symmetries T_s
bool[] transforms_look_alike           # per transform: the colours agree as well

geometry_msgs/Vector3[] axes           # continuous symmetries: unit axis directions ...
geometry_msgs/Point[] axis_points      # ... and a point on each axis
bool[] axes_look_alike
