# FrameInstances.msg: the registered instances of one frame
std_msgs/Header header             # the colour image's header
uint32 frame_index                 # position of the frame in the sequence, 0-based
string world_frame                 # frame of the poses and points
geometry_msgs/Pose camera_pose     # colour optical frame in the world frame
geometry_msgs/Pose antenna_pose    # RFID antenna frame in the world frame
sensor_msgs/Image labels           # 16UC1 segmentation: region id per pixel, 0 = background
sensor_msgs/Image track_mask       # 16UC1 candidate id per pixel, 0 = none
FrameInstance[] instances
