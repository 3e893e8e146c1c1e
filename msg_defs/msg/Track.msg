# Track.msg: one registered object instance (an element of X), world frame
uint32 track_id               # stable id (>= 1)
geometry_msgs/Point centroid  # mean of the points (m)
uint32 point_count            # points in the cloud
uint32 seen_count             # frames where it was segmented
uint32 expected_count         # frames where it should have been visible (>= seen_count)
uint32[] frame_indices        # frames where it was seen, sorted
float64[] frame_centroids     # its centroid in each of those frames, x y z per frame (m)
float64[] points              # voxel-downsampled cloud, x y z per point (m)
