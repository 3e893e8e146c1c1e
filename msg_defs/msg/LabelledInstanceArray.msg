# LabelledInstanceArray.msg: the objects of one labelled mask
std_msgs/Header header        # the colour image's header
uint32 frame_index            # position of the frame in the sequence, 0-based
LabelledInstance[] instances
