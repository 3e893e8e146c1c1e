# TagReadArray.msg
std_msgs/Header header          # frame_id: the antenna frame
TagRead[] reads
