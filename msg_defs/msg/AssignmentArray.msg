# AssignmentArray.msg: the scene's tag -> track assignments, re-solved as evidence accrues
std_msgs/Header header        # stamp of the newest frame used; frame_id: the world frame
uint32 frames                 # frames used in this solution
uint32 tracks                 # registered tracks
bool is_final                 # true once the sequence was finalised
string matcher                # matcher name
Assignment[] assignments      # one per tag seen, sorted by EPC
uint32[] unmatched_tracks     # tracks that carry no tag
