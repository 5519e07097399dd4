# State of one vehicle in the map frame (REP-103: x east, y north, yaw counter-clockwise
# from +x). SI units throughout.

uint8 ROUTE_LEFT=0
uint8 ROUTE_STRAIGHT=1
uint8 ROUTE_RIGHT=2

uint32 id             # vehicle id, unique within an episode; the ego is 0
float64 x             # m, centre of the vehicle's bounding box
float64 y             # m
float64 yaw           # rad, heading
float64 speed         # m/s, along the heading, >= 0
float64 acceleration  # m/s^2, longitudinal
float64 length        # m, bounding box
float64 width         # m, bounding box
uint8 route           # ROUTE_* of the vehicle's path through the intersection
uint8 lane            # entry lane index, 0 = innermost (next to the centre line)
float64 path_s        # m, arc length of the box centre along the vehicle's own path
bool yielding         # true while the vehicle is braking to yield to the ego
