# TrackArray.msg: the registered tracks after the newest frame (pruned and merged)
std_msgs/Header header        # stamp of the newest frame registered; frame_id: the world frame
uint32 frames                 # frames registered so far
uint32 candidates             # instance candidates held before pruning
Track[] tracks                # sorted by track_id
uint32[] joined                # with registration.join_pieces: track_a, track_b, frames their segments were joined (triples)
