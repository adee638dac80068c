# imu_bridge's database writer. `/**:` applies to the node whatever its name or namespace.
# ros2 run imu_bridge db_writer --ros-args --params-file config/db_writer.yaml
# Every parameter: docs/parameters.md; the schema, queries and durability: docs/database.md.
/**:
  ros__parameters:
    # sqlite:///absolute/path.sqlite3, or postgresql://user@host:5432/dbname (the password in
    # database.password_file, never in the URL). Empty: $ROS_HOME/imu_bridge/imu.sqlite3.
    database:
      url: ""
      synchronous: normal
    topics: [imu_data]
    temperature_topics: [temperature]
    mag_topics: [mag]             # sensor_msgs/MagneticField, from boards that send "mag"
    # A fleet bridge (mqtt.topic esp32/+/imu): follow every device's topics as they appear.
    # discover: ["/*/imu_data", "/*/temperature", "/*/mag"]
    commit:
      interval_s: 0.25
      max_rows: 5000
    queue:
      max_rows: 1000000
