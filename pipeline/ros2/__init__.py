"""ROS 2 messages without ROS: schemas, decoding to the vocabulary, writing logs."""
