# One STF fingertip sample (Shadow's sr_robot_msgs/MST).
time timestamp
# 17 points (x, y, z): raw 3-axis Hall readings per taxel.
geometry_msgs/Point[] magnetic_data
# 17 values, degrees C.
float32[] temperature_data
# -1 disabled, 0 OK, > 0 error.
int8 status
