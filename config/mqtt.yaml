# imu_bridge over MQTT. `/**:` applies to the node whatever its name or namespace.
# ros2 run imu_bridge lifecycle_node --ros-args --params-file config/mqtt.yaml
/**:
  ros__parameters:
    transport: mqtt
    frame_id: imu_link
    mqtt:
      host: localhost
      port: 1883
      topic: esp32/imu
      qos: 1
      keepalive: 20
      clean_session: true
      client_id: ""       # empty: unique per process
