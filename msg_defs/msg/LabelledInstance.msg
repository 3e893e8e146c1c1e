# LabelledInstance.msg: one EPC-labelled object in one labelled mask
uint16 label                  # pixel value of the object in the labelled mask
string epc                    # EPC of the tag the object carries, upper-case hex
string category               # class name from the label map (the EPC when there is none)
float32 confidence            # confidence of the tag -> track assignment, in [0, 1]
uint32 track_id               # registered track the object belongs to (>= 1)
uint32 area                   # pixels
uint32 bbox_x                 # bounding box left column (px)
uint32 bbox_y                 # bounding box top row (px)
uint32 bbox_width             # px
uint32 bbox_height            # px
geometry_msgs/Point centroid  # track centroid in the world frame (m)
