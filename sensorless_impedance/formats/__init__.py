"""ROS formats at the edge of the core: the CDR codecs of the 1 kHz messages and rosbag2 bags."""
