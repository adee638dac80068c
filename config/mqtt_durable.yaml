# imu_bridge over MQTT, durable: what the board handed to the broker waits there while the bridge
# is away, and what the bridge published waits in it while the writer is away. Use with
# config/db_writer_durable.yaml, and a broker with persistence (docs/durable.md).
# ros2 run imu_bridge lifecycle_node --ros-args --params-file config/mqtt_durable.yaml
/**:
  ros__parameters:
    transport: mqtt
    frame_id: imu_link
    mqtt:
      host: localhost
      port: 1883
      topic: esp32/imu
      qos: 1                      # the broker keeps QoS 1 messages for a session that is away
      keepalive: 20
      clean_session: false        # ... this one: it outlives a crashed or killed bridge
      client_id: imu_bridge_1     # fixed, so that the next bridge resumes the same session
    device_time:                  # a board that sends its time ("t") keeps it across restarts:
      state_file: ~/.ros/imu_bridge/device_clocks.json  # replayed samples keep true stamps
    qos:
      durability: transient_local # the last qos.depth messages wait for a writer that restarts
      depth: 6000                 # 60 s at 100 Hz, about 3 MB per topic
      wait_for_subscriber: true   # read once the writer hears imu_data: a bridge killed before
                                  # that has taken nothing from the broker
