# FrameInstance.msg: one segmented region of one frame, back-projected into the world frame
uint16 label                  # id of the region in FrameInstances.labels
uint32 candidate_id           # instance candidate it was registered to (>= 1; see TrackArray)
uint32 pixel_count            # pixels of the region
geometry_msgs/Point centroid  # mean of the points, world frame (m)
float64[] points              # voxel-downsampled world cloud, x y z per point (m)
float32[] pixels              # where each point lies in the colour image, u v per point (px); empty: unknown
