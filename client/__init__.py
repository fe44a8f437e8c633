"""The robot side: open a session, send odometry and scans, read poses, acks and errors. Needs only proto/ and zenoh."""
