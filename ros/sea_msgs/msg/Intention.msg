# One ranked intention: what the robot is about to do, and where on the object it happens.

uint32 rank                          # 1: the most likely
string action                        # the model's action label, e.g. "cut_with"
string object                        # the model's object label, e.g. "knife"
string caption                       # e.g. "I will cut with the knife"
float64 score                        # the pair's score (joint ranking) in [0, 1]
float64 action_score                 # the action head's probability
float64 object_score                 # the object head's probability
bool known_pair                      # whether the model lists this (action, object) pair

# The intention's heatmap, when it has one (the top intention by default): statistics in
# heatmap pixels; scale_x, scale_y are image pixels per heatmap pixel.
bool has_heatmap
uint32 peak_x
uint32 peak_y
sensor_msgs/RegionOfInterest bbox    # the region at or above the threshold (empty when none)
float32 coverage                     # the share of the map at or above the threshold
float32 scale_x
float32 scale_y
