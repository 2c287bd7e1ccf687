rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 7950000048
  files:
  - duration:
      nanoseconds: 7950000048
    message_count: 1120
    path: elevation_left_gyro_8s.bag.db3
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 1120
  relative_file_paths:
  - elevation_left_gyro_8s.bag.db3
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: sqlite3
  topics_with_message_count:
  - message_count: 160
    topic_metadata:
      name: /reference/joint_states
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 320
    topic_metadata:
      name: /wimu/raw
      offered_qos_profiles: ''
      serialization_format: cdr
      type: wimu_ros/msg/WimuPacket
      type_description_hash: 
        RIHS01_3d41a614694614686df55123c67a41b7175f372d9e4f0d59912aa7f9c53bf5de
  - message_count: 160
    topic_metadata:
      name: /wimu/upper_arm/imu/mag
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/MagneticField
      type_description_hash: 
        RIHS01_e80f32f56a20486c9923008fc1a1db07bbb273cbbf6a5b3bfa00835ee00e4dff
  - message_count: 160
    topic_metadata:
      name: /wimu/upper_arm/imu/data_raw
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/Imu
      type_description_hash: 
        RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b
  - message_count: 160
    topic_metadata:
      name: /wimu/forearm/imu/mag
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/MagneticField
      type_description_hash: 
        RIHS01_e80f32f56a20486c9923008fc1a1db07bbb273cbbf6a5b3bfa00835ee00e4dff
  - message_count: 160
    topic_metadata:
      name: /wimu/forearm/imu/data_raw
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/Imu
      type_description_hash: 
        RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b
  version: 8
