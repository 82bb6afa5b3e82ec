# All fingertips of one hand (Shadow's sr_robot_msgs/MSTAll).
Header header
# Slots FF, MF, RF, LF, TH; on a Lite the LF slot has status -1.
MST[5] tactiles
