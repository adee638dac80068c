# imu_bridge over a serial line. `/**:` applies to the node whatever its name or namespace.
# ros2 run imu_bridge lifecycle_node --ros-args --params-file config/serial.yaml
/**:
  ros__parameters:
    transport: serial
    frame_id: imu_link
    serial:
      port: /dev/ttyUSB0
      baud_rate: 115200
