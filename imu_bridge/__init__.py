"""Bring an ESP32 + IMU onto the ROS 2 graph as ``sensor_msgs/Imu``."""
