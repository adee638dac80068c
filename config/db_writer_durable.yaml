# imu_bridge's database writer, durable: with config/mqtt_durable.yaml on the bridge, a writer
# that starts or restarts takes what the bridge kept meanwhile; nothing is stored twice.
# ros2 run imu_bridge db_writer --ros-args --params-file config/db_writer_durable.yaml
/**:
  ros__parameters:
    database:
      url: ""                     # empty: $ROS_HOME/imu_bridge/imu.sqlite3
      synchronous: normal
    topics: [imu_data]
    temperature_topics: [temperature]
    mag_topics: [mag]             # sensor_msgs/MagneticField, from boards that send "mag"
    qos:
      durability: transient_local # takes the bridge's history, which a volatile one would not
      depth: 6000                 # at least the bridge's: the history arrives in one burst
