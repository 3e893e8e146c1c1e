# Assignment.msg: the outcome for one tag
string epc                    # EPC, upper-case hex
uint16 label                  # pixel value of the tag's object in labelled masks (0 = none)
string category               # class name from the label map (the EPC when there is none)
bool matched                  # false: no track carries this tag (see reason)
uint32 track_id               # assigned track (0 when not matched)
float32 confidence            # in [0, 1]
float32 reward                # the paper's reward r of the pair (weighted instants)
float32 normalised_reward     # r / weight of the instants with data, in [0, 1]
uint32 reads                  # tag reads used
string reason                 # why the tag is unmatched ('' when matched)
