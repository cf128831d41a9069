# sea-serve's answer to one camera frame: the ranked intentions, or why there are none.

uint8 OK = 0
uint8 STALE = 1                      # older than its max_age when a model thread took it
uint8 SUPERSEDED = 2                 # a newer frame of the same input replaced it
uint8 ERROR = 3                      # error_code and error_message say why

std_msgs/Header header               # the input image's header, copied (stamp, frame_id)
string model_name
string model_version
uint8 outcome
string error_code                    # sea-serve's error code (empty when OK)
string error_message
Intention[] intentions               # best first
uint32 image_width                   # the image as displayed (after EXIF orientation)
uint32 image_height
float64 queue_ms
float64 preprocess_ms
float64 inference_ms
float64 postprocess_ms
