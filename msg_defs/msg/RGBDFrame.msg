# RGBDFrame.msg: one synchronised colour + depth frame with camera and antenna poses
std_msgs/Header header             # the colour image's header (stamp, colour optical frame)
sensor_msgs/Image color            # rgb8
sensor_msgs/Image depth            # aligned to colour: 16UC1 (mm, 0 = no data) or 32FC1 (m)
sensor_msgs/CameraInfo camera_info # intrinsics of the colour image (k row-major 3x3)
string world_frame                 # frame the two poses are expressed in
geometry_msgs/Pose camera_pose     # colour optical frame in the world frame
geometry_msgs/Pose antenna_pose    # RFID antenna frame in the world frame
uint32 frame_index                 # position of the frame in the sequence, 0-based
